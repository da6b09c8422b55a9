"""Where the reproduction's tasks run: in this process (default) or on Ray (optional extra ``[ray]``).

A :class:`Task` is one (experiment, case, planner variant, chunk of trials). :func:`run_task` runs it with
:func:`~torchbamdp.simulate` on the trials' own random streams (``trial_ids``), so its rows do not depend on
how the trials are chunked or where the chunk runs: a Ray run gives the rows of a local run with the same seed.

Logs are written atomically per task: into ``<out>/<key>.partial-<id>/`` first, then the folder is
renamed to ``<out>/<key>/`` together with its ``rows.json``. A folder without the ``.partial`` suffix is
therefore always complete (resume skips it); a task lost with its worker leaves only a ``.partial`` folder,
which the retry deletes before it starts. No trial is ever logged twice, and no half-written log is kept.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence

from .atomic import OutputError, atomic_write

__all__ = ["PlannerSpec", "Task", "run_task", "Executor", "LocalExecutor", "RayExecutor", "make_executor",
           "EXECUTORS", "PARTIAL"]

EXECUTORS = ("local", "ray")
PARTIAL = ".partial-"
ROWS = "rows.json"


@dataclass(frozen=True)
class PlannerSpec:
    """One planner variant of an experiment.

    Attributes:
        label: the name in tables and figures (``"MPC"``, ``"MCTS n=2000"``, ``"MPC swapped x0"``).
        planner: ``"mcts"``, ``"mpc"``, ``"rollout"`` or ``"pathwise-mpc"``
            (:func:`~torchbamdp.planners.factory.make_planner`).
        iterations: MCTS iterations per step (None: the model's Table I preset).
        in_flight: MCTS simulations in flight per tree (None: ``planners.factory.default_in_flight``, min(n // 20, 20)).
        mpc: :class:`~torchbamdp.planners.MPCConfig` fields changed from the baseline's.
        dpw: :class:`~torchbamdp.planners.DPWConfig` fields changed from the preset.
        options: config fields of the other planners (``pathwise-mpc``:
            :class:`~torchbamdp.planners.PathwiseMPCConfig`), passed to ``make_planner``.
        order: the closed loop's order (``"propagate-first"`` or the literal Algorithm 1, ``"paper"``).
        planner_model_options: model options of the planner's own model (None: the scenario's); e.g.
            ``{"b_form": "physical"}`` plans with B = [dt/m, dt^2/(2m)] against the printed system.
        paper_label: the planner's name in the paper's results (None: not in the paper).
        oracle_params: run with the true parameters (``simulate(oracle_params=True)``: the oracle bound).
        rollout_gains: the roll-out policy (MCTS) or the policy run alone (``"rollout"``): a gains file
            (``torchbamdp tune --out``), or ``"tuned-belief-feedback"``: the packaged 1D belief-feedback gains
            tuned at the process noise nearest the case's (0.1 or 1.0, on a log scale; docs/results.md,
            "Tuned roll-out policies"). None: the paper's position controller.
    """

    label: str
    planner: str
    iterations: int | None = None
    in_flight: int | None = None
    mpc: Mapping[str, Any] = field(default_factory=dict)
    dpw: Mapping[str, Any] = field(default_factory=dict)
    options: Mapping[str, Any] = field(default_factory=dict)
    order: str = "propagate-first"
    planner_model_options: Mapping[str, Any] | None = None
    paper_label: str | None = None
    oracle_params: bool = False
    rollout_gains: str | None = None

    def make(self, scenario):
        """The planner for ``scenario`` (built on the scenario's model, or on the planner model's options)."""
        from .planners.factory import make_planner

        sc = scenario if self.planner_model_options is None else \
            scenario.replace(model_options={**dict(scenario.model_options), **dict(self.planner_model_options)})
        model = sc.make_model()
        if self.planner == "mpc":  # (MPC takes no filter, iterations or roll-out policy)
            return make_planner("mpc", model, **dict(self.mpc))
        policy = None if self.rollout_gains is None else _load_gains(self.rollout_gains, sc, model)
        return make_planner(self.planner, model, iterations=self.iterations, in_flight=self.in_flight,
                            filter=sc.make_filter(model), rollout_policy=policy, **dict(self.dpw),
                            **dict(self.options))


TUNED_GAINS = {0.1: "gains_1d_tuned-belief-feedback_sigma0.1.json", 1.0: "gains_1d_tuned-belief-feedback_sigma1.json"}


def _load_gains(gains: str, scenario, model):
    """The policy of ``PlannerSpec.rollout_gains`` for ``scenario`` (see there)."""
    import math

    from .tuning.policies import load_policy

    if gains == "tuned-belief-feedback":
        from importlib.resources import as_file, files

        sigma = float(scenario.process_noise_std)
        near = min(TUNED_GAINS, key=lambda s: abs(math.log(s) - math.log(max(sigma, 1e-12))))
        with as_file(files("torchbamdp").joinpath("data", TUNED_GAINS[near])) as path:
            return load_policy(path, model)
    return load_policy(gains, model)


@dataclass(frozen=True)
class Task:
    """One unit of work: a planner variant on one case, for a chunk of trials.

    Attributes:
        key: the task's log folder relative to the output folder (unique within a run).
        experiment: the experiment's name. case: the case's index. swept, x: the swept variable and value.
        scenario: the :class:`~torchbamdp.Scenario`.
        spec: the :class:`PlannerSpec`.
        trial_ids: the trials' ids (their random streams), a contiguous chunk of 0..trials-1.
        seed: the environment seed (the same for every planner: paired trials).
        steps: closed-loop steps per trial.
        extra: more fields copied into every row (e.g. the grid coordinates of a value-of-information cell).
    """

    key: str
    experiment: str
    case: int
    swept: str
    x: float
    scenario: Any
    spec: PlannerSpec
    trial_ids: tuple[int, ...]
    seed: int
    steps: int
    extra: Mapping[str, Any] = field(default_factory=dict)


def _final_dir(out: Path, task: Task) -> Path:
    return Path(out) / task.key


def done_rows(out: str | Path, task: Task) -> list[dict] | None:
    """The rows of a task already completed under ``out`` (its renamed folder holds ``rows.json``), or None."""
    f = _final_dir(Path(out), task) / ROWS
    if not f.is_file():
        return None
    try:
        return json.loads(f.read_text())
    except ValueError:
        return None


def remove_partials(out: str | Path, task: Task) -> int:
    """Delete the ``.partial-*`` folders that lost attempts of ``task`` left; return how many."""
    final = _final_dir(Path(out), task)
    n = 0
    if final.parent.is_dir():
        for p in final.parent.glob(final.name + PARTIAL + "*"):
            shutil.rmtree(p, ignore_errors=True)
            n += 1
    return n


def run_task(task: Task, out: str | Path, *, on_step: Callable[[int, dict], None] | None = None) -> list[dict]:
    """Run one task (in this process or on a worker) and return one row per trial.

    Already complete under ``out`` (a retry after the rename, or a resumed run): its rows are returned and
    nothing runs. Otherwise the stale ``.partial`` folders of the task are deleted, the trials run into a
    fresh ``.partial`` folder, ``rows.json`` is written there, and the folder is renamed into place.
    """
    import torch

    from .simulation import simulate

    out = Path(out)
    rows = done_rows(out, task)
    if rows is not None:
        return rows
    torch.set_num_threads(1)
    remove_partials(out, task)
    final = _final_dir(out, task)
    tmp = final.with_name(final.name + PARTIAL + uuid.uuid4().hex[:8])
    try:
        tmp.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # a full disk, a vanished folder: name it
        raise OutputError(e.errno, f"{tmp.parent}: cannot create the task's folder ({e.strerror or e})") from None
    planner = task.spec.make(task.scenario)
    t0 = time.perf_counter()
    tr = simulate(task.scenario, planner, trials=len(task.trial_ids), steps=task.steps,
                  trial_ids=list(task.trial_ids),
                  order=task.spec.order, record=tmp, seed=task.seed, planner_name=task.spec.label, on_step=on_step,
                  oracle_params=task.spec.oracle_params,
                  extra_config={"sweep": {"name": task.experiment, "swept": task.swept, "x": task.x,
                                          "planner": task.spec.label, "case": task.case, **dict(task.extra)}})
    wall = time.perf_counter() - t0
    B = len(task.trial_ids)
    totals = tr.total_reward.tolist()
    btotals = tr.belief_rewards.sum(1).tolist()
    fails = (~tr.update_ok).sum(1).tolist() if tr.update_ok is not None else [0] * B
    fallbacks = [0] * B
    for info in tr.planner_info:  # MPC: how often the solve failed and the fallback acted
        fb = info.get("fallback") if isinstance(info, dict) else None
        if fb is not None:
            for i, f in enumerate(fb.tolist()):
                fallbacks[i] += int(f)
    ms = float(tr.plan_time_s.median()) * 1e3 / B
    rows = []
    for i, tid in enumerate(task.trial_ids):
        rows.append({"experiment": task.experiment, "model": task.scenario.model_label, "case": task.case,
                     "swept": task.swept, "x": task.x, **dict(task.extra), "planner": task.spec.label,
                     "trial": int(tid), "seed": task.seed, "steps": task.steps, "total_reward": float(totals[i]),
                     "belief_total_reward": float(btotals[i]), "update_failures": int(fails[i]),
                     "mpc_fallbacks": int(fallbacks[i]), "ms_per_step": ms, "task_s": wall,
                     "log": f"{task.key}/trial_{int(tid):03d}.mcap"})
    atomic_write(tmp / ROWS, json.dumps(rows, allow_nan=True))
    try:
        os.rename(tmp, final)
    except OSError:  # another attempt finished first: keep its folder, drop ours
        shutil.rmtree(tmp, ignore_errors=True)
        theirs = done_rows(out, task)
        if theirs is None:
            raise
        return theirs
    return rows


class Executor(Protocol):
    """Runs tasks and returns their rows.

    Contract: ``run(tasks, out, progress=...)`` returns one list of rows per task, in the order of ``tasks``,
    each equal to ``run_task(task, out)`` in this process; logs end up under ``out/<task.key>/`` as
    :func:`run_task` writes them. ``progress(done, total, task, seconds)`` is called after each task.
    """

    name: str

    def run(self, tasks: Sequence[Task], out: Path, *,
            progress: Callable[[int, int, Task, float], None] | None = None) -> list[list[dict]]: ...


class LocalExecutor:
    """The default: every task in this process, one after another (trials of a task run batched)."""

    name = "local"

    def run(self, tasks, out, *, progress=None):
        results = []
        for i, task in enumerate(tasks):
            t0 = time.perf_counter()
            results.append(run_task(task, out))
            if progress:
                progress(i + 1, len(tasks), task, time.perf_counter() - t0)
        return results


class RayExecutor:
    """Each task a Ray task (``pip install -e '.[ray]'``).

    Args:
        address: a running cluster's address (``ray start --head`` prints it; ``"auto"`` finds a local one);
            None (default) starts a local Ray in this process.
        num_cpus: CPUs of the local Ray (None: all); each task uses one.
        max_retries: Ray's retries of a task whose worker died (default 3); the retry replaces the lost
            attempt's ``.partial`` folder.
        task_fn: the function run on the workers (default :func:`run_task`; tests inject faults here).
        runtime_env: Ray's runtime environment (default: this process's ``PYTHONPATH`` passed on, so local
            workers import the same torchbamdp; on a cluster install torchbamdp on every node or pass
            ``{"working_dir": ...}``).

    The output folder must be shared by the driver and every worker (a network file system on a cluster).
    """

    name = "ray"

    def __init__(self, *, address: str | None = None, num_cpus: int | None = None, max_retries: int = 3,
                 task_fn: Callable | None = None, runtime_env: dict | None = None) -> None:
        try:
            import ray  # noqa: F401, PLC0415
        except ImportError:
            raise ValueError("executor: 'ray' needs the optional extra: pip install -e '.[ray]'") from None
        if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
            raise ValueError(f"max_retries: expected an integer >= 0, got {max_retries!r}")
        self.address = address
        self.num_cpus = num_cpus
        self.max_retries = max_retries
        self.task_fn = task_fn or run_task
        if runtime_env is None and os.environ.get("PYTHONPATH"):
            runtime_env = {"env_vars": {"PYTHONPATH": os.environ["PYTHONPATH"]}}
        self.runtime_env = runtime_env

    def _init(self):
        import ray  # noqa: PLC0415

        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if self.runtime_env:
                kw["runtime_env"] = self.runtime_env
            if self.address is not None:
                ray.init(address=self.address, **kw)
            else:
                ray.init(num_cpus=self.num_cpus, **kw)
        return ray

    def run(self, tasks, out, *, progress=None):
        ray = self._init()
        remote = ray.remote(num_cpus=1, max_retries=self.max_retries)(self.task_fn)
        out_s = str(Path(out).resolve())
        t0 = {}
        refs = []
        for task in tasks:
            ref = remote.remote(task, out_s)
            refs.append(ref)
            t0[ref] = time.perf_counter()
        index = {r: i for i, r in enumerate(refs)}
        results: list[list[dict] | None] = [None] * len(tasks)
        pending = list(refs)
        done = 0
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for r in ready:
                i = index[r]
                results[i] = ray.get(r)
                done += 1
                if progress:
                    progress(done, len(tasks), tasks[i], time.perf_counter() - t0[r])
        return results  # type: ignore[return-value]


def make_executor(name: str, *, address: str | None = None, num_cpus: int | None = None) -> Executor:
    """``"local"`` (default, no extra needed) or ``"ray"``."""
    if name == "local":
        if address is not None:
            raise ValueError("address: only used with executor 'ray'")
        return LocalExecutor()
    if name == "ray":
        return RayExecutor(address=address, num_cpus=num_cpus)
    raise ValueError(f"executor: expected one of {EXECUTORS}, got {name!r}")
