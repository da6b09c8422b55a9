"""The paper's experiments as data: named sweeps, planner construction, and a sweep runner writing CSV."""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch

from .planners.factory import IN_FLIGHT_DIVISOR, IN_FLIGHT_MAX, PLANNERS, default_in_flight, make_planner
from .planners.presets import preset_for
from .paper import PAPER_X
from .scenarios import Scenario, default_scenario
from .simulation import Trajectory, simulate

__all__ = ["PLANNERS", "PAPER_X", "default_in_flight", "make_planner", "Case", "Sweep", "SWEEPS", "run_sweep", "load_sweep"]

_SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.=+-]{0,99}")


@dataclass(frozen=True)
class Case:
    """One point of a sweep: a scenario and the value of the swept variable."""

    scenario: Scenario
    swept: str
    x: float


@dataclass(frozen=True)
class Sweep:
    """A grid of cases, each run with every planner on the same seeds."""

    name: str
    cases: tuple[Case, ...]
    planners: tuple[str, ...] = ("mpc", "mcts")
    iterations: tuple[int | None, ...] = (None,)
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _SAFE_NAME.fullmatch(self.name):
            raise ValueError(f"sweep name: expected letters, digits and . _ = + - (not starting with . or -, "
                             f"at most 100 characters), got {self.name!r}")
        if not self.cases:
            raise ValueError(f"sweep {self.name!r}: no cases (an empty \"values\" list?)")
        for p in self.planners:
            if p not in PLANNERS:
                raise ValueError(f"sweep {self.name!r}: planner {p!r} not in {PLANNERS}")
        if not self.planners:
            raise ValueError(f"sweep {self.name!r}: no planners")
        for n in self.iterations:
            if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
                raise ValueError(f"sweep {self.name!r}: iterations: expected integers >= 1 (or null for the "
                                 f"preset), got {n!r}")

    def replace(self, **changes) -> "Sweep":
        return replace(self, **changes)

    @property
    def n_runs(self) -> int:
        """Number of simulate calls: cases x planners (MCTS once per iteration count)."""
        per_case = sum(len(self.iterations) if p == "mcts" else 1 for p in self.planners)
        return len(self.cases) * per_case


def _noise_sweep(name: str, model: str, sigmas: Sequence[float], planners=("mpc", "mcts"), iterations=(None,)):
    base = default_scenario(model)
    return Sweep(name, tuple(Case(base.replace(process_noise_std=s), "process_noise_std", s) for s in sigmas),
                 planners, iterations)


def _mass_sweep(name: str, model: str, stds: Sequence[float], noise_var: float, planners=("mpc", "mcts"),
                iterations=(None,)):
    base = default_scenario(model).replace(process_noise_std=math.sqrt(noise_var))
    return Sweep(name, tuple(Case(base.with_mass_std(s), "initial_mass_std", s) for s in stds), planners,
                 iterations)


SWEEPS: dict[str, Callable[[], Sweep]] = {
    # The paper's figures at its x values (PAPER_X) and settings, on the library's default scenarios (1D: the
    # filter on 1/m); ``torchbamdp reproduce`` runs the same grids with the paper's literal 1D filter (on m).
    # Fig. process1D: sigma on a log axis
    "1d-process-noise": lambda: _noise_sweep("1d-process-noise", "double-integrator", PAPER_X["process1D"]),
    # Fig. mass1D: process noise variance 3.0, initial mass std swept
    "1d-mass-uncertainty": lambda: _mass_sweep("1d-mass-uncertainty", "double-integrator", PAPER_X["mass1D"], 3.0),
    # Fig. rewardcomp: process noise variance 1.0, initial mass variance 10, L1 and L2
    "1d-l1-vs-l2": lambda: Sweep("1d-l1-vs-l2", tuple(
        Case(default_scenario().replace(process_noise_std=1.0, reward=r), "reward_function", i)
        for i, r in enumerate(("l1", "l2")))),
    # Fig. process2D, with MCTS n = 10 and 100
    "pm-process-noise": lambda: _noise_sweep("pm-process-noise", "planar-manipulation", PAPER_X["process2D"],
                                             iterations=(10, 100)),
    # Fig. mass2D: process noise std 0.1 (variance 0.01), initial mass std swept
    "pm-mass-uncertainty": lambda: _mass_sweep("pm-mass-uncertainty", "planar-manipulation", PAPER_X["mass2D"],
                                               0.01, iterations=(10, 100)),
}


def load_sweep(name_or_file: str) -> Sweep:
    """A named sweep, or a JSON file ``{"name", "base": {Scenario fields}, "swept": field, "values": [...],
    "planners": [...], "iterations": [...]}``. ``swept`` may be any Scenario field or ``initial_mass_std``.
    Every problem raises a ValueError naming the file and the field."""
    if name_or_file in SWEEPS:
        return SWEEPS[name_or_file]()
    path = Path(name_or_file)
    if not path.is_file():
        raise ValueError(f"sweep: expected one of {sorted(SWEEPS)} or a readable JSON file, got {name_or_file!r}")
    where = f"sweep file {str(path)!r}"
    try:
        spec = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{where}: not readable JSON ({e})") from None
    if not isinstance(spec, dict):
        raise ValueError(f"{where}: expected a JSON object with name, base, swept, values, got a "
                         f"{type(spec).__name__}")
    known = {"name", "base", "swept", "values", "planners", "iterations"}
    if set(spec) - known:
        raise ValueError(f"{where}: unknown keys {sorted(set(spec) - known)} (expected {sorted(known)})")
    for key in ("swept", "values"):
        if key not in spec:
            raise ValueError(f"{where}: missing {key!r}")
    base_spec = spec.get("base", {})
    if not isinstance(base_spec, dict):
        raise ValueError(f"{where}: \"base\": expected an object of Scenario fields, got {base_spec!r}")
    scenario_fields = {f.name for f in fields(Scenario)}
    if set(base_spec) - scenario_fields:
        raise ValueError(f"{where}: \"base\": unknown Scenario fields {sorted(set(base_spec) - scenario_fields)}")
    try:
        base = default_scenario(base_spec.get("model", "double-integrator")).replace(**base_spec)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{where}: \"base\": {e}") from None
    swept, values = spec["swept"], spec["values"]
    if swept != "initial_mass_std" and swept not in scenario_fields - {"model"}:
        raise ValueError(f"{where}: \"swept\": expected initial_mass_std or a Scenario field "
                         f"({sorted(scenario_fields - {'model'})}), got {swept!r}")
    if not isinstance(values, list) or not values:
        raise ValueError(f"{where}: \"values\": expected a non-empty list, got {values!r}")
    cases = []
    for v in values:
        try:
            sc = base.with_mass_std(float(v)) if swept == "initial_mass_std" else base.replace(**{swept: v})
        except (ValueError, TypeError) as e:
            raise ValueError(f"{where}: \"values\": {v!r} for {swept}: {e}") from None
        x = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else float(len(cases))
        cases.append(Case(sc, swept, x))
    planners = spec.get("planners", ["mpc", "mcts"])
    if not isinstance(planners, list) or not all(isinstance(p, str) for p in planners):
        raise ValueError(f"{where}: \"planners\": expected a list of names from {PLANNERS}, got {planners!r}")
    iterations = spec.get("iterations", [None])
    if not isinstance(iterations, list) or not iterations:
        raise ValueError(f"{where}: \"iterations\": expected a non-empty list of integers >= 1, got "
                         f"{iterations!r}")
    try:
        return Sweep(spec.get("name", path.stem), tuple(cases), tuple(planners), tuple(iterations))
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


def run_sweep(sweep: Sweep, *, trials: int | None = None, steps: int | None = None, seed: int = 0,
              out: Path | None = None, in_flight: int | None = None, record: bool | Path = True,
              progress: Callable[[str], None] | None = None, run_name: str | None = None,
              on_run: Callable[[str, int], None] | None = None,
              on_step: Callable[[int, dict], None] | None = None, filter: str | None = None,
              param_form: str | None = None,
              rollout_gains: str | Path | None = None, executor: Any = None,
              planner_options: Mapping[str, Mapping[str, Any]] | None = None,
              oracle_params: bool = False, filter_options: Mapping[str, Any] | None = None) -> list[dict]:
    """Run every case with every planner on the same seed; return (and write as CSV) the result rows.

    ``filter`` (``"ekf"``, ``"iekf"``, ``"ukf"``, ``"pf"``), ``filter_options`` (fields of its config, e.g.
    ``{"particles": 10000}``) and ``param_form`` (``"mass"``, ``"inverse"``) override the cases' scenarios; the
    scenario's filter makes every belief update (closed loop and the planner's G).

    The sweep run gets one unique name ``run_name`` (default :func:`~torchbamdp.recording.run_folder_name`:
    time, sweep name, seed and a random tag). With ``out`` the rows are written to ``<out>/<run_name>.csv``
    (rewritten atomically after every case, so concurrent sweeps never share a table; every row has the
    ``seed``). With ``record`` (default) every run is logged to MCAP under ``<out or default_runs_dir()>/
    <run_name>/<case index>_<swept>=<x>_<planner>/trial_NNN.mcap``.

    Args:
        progress: called with a one-line description before each run (older interface).
        on_run: called as ``on_run(label, steps)`` before each run (progress bars).
        on_step: passed to :func:`~torchbamdp.simulate` for every run.
        rollout_gains: a ``gains.json`` (``torchbamdp tune``): the roll-out policy of MCTS and the ``rollout``
            planner in every case (recorded in the logs' config as ``rollout_gains``).
        executor: a :class:`~torchbamdp.executors.Executor` (e.g. ``make_executor("ray")``) that runs each
            (case, planner) as a task instead of this loop; the rows are the same, logs are always written
            (``record=False`` is ignored), ``on_run``/``on_step`` are not called.
        planner_options: planner name -> config fields changed from its preset (``{"mcts": {"reward_at":
            "sample"}}``; :func:`make_planner`'s ``changes``), recorded in every log's planner config.
        oracle_params: every run with the true parameters (``simulate(oracle_params=True)``: the oracle bound).
    """
    from .recording.writer import default_runs_dir, run_folder_name

    if executor is not None:
        if rollout_gains is not None:
            raise ValueError("rollout_gains: not supported with an executor yet; run the sweep locally")
        return _run_sweep_on(executor, sweep, trials=trials, steps=steps, seed=seed, out=out, in_flight=in_flight,
                             record=record, progress=progress, run_name=run_name, filter=filter,
                             param_form=param_form, planner_options=planner_options, oracle_params=oracle_params,
                             filter_options=filter_options)
    opts = {k: dict(v) for k, v in (planner_options or {}).items()}

    rows = []
    name = run_name or run_folder_name(f"sweep-{sweep.name}", "all", seed=seed)
    folder = None
    if record is not False:
        root = Path(record) if not isinstance(record, bool) else (Path(out) if out is not None else default_runs_dir())
        folder = root / name
    for ci, case in enumerate(sweep.cases):
        sc = _case_scenario(case, filter, param_form, filter_options)
        model = sc.make_model()
        flt = sc.make_filter(model)
        for pname in sweep.planners:
            for n in (sweep.iterations if pname == "mcts" else (None,)):
                extra_cfg = {}
                pol = None
                if rollout_gains is not None and pname in ("mcts", "rollout", "pathwise-mpc"):
                    from .tuning.policies import load_policy

                    pol = load_policy(rollout_gains, model)
                    extra_cfg = {"rollout_gains": {"path": str(rollout_gains), **pol.config_dict()}}
                planner = make_planner(pname, model, iterations=n, in_flight=in_flight, filter=flt,
                                       rollout_policy=pol, **opts.get(pname, {}))
                label = pname if pname != "mcts" else f"mcts n={planner.config.n_iterations}"
                T = steps or sc.steps
                if progress:
                    progress(f"{sweep.name}: {case.swept}={case.x:g} {label}")
                if on_run:
                    on_run(f"{case.swept}={case.x:g} {label}", T)
                tag = f"{ci:02d}_{case.swept}={case.x:g}_{label.replace(' ', '')}"
                rec = False if folder is None else folder / tag
                tr: Trajectory = simulate(sc, planner, trials=trials or sc.trials, steps=T, seed=seed, record=rec, filter=flt,
                                          planner_name=label, on_step=on_step, oracle_params=oracle_params,
                                          extra_config={"sweep": {"name": sweep.name, "swept": case.swept,
                                                                  "x": case.x, "planner": label,
                                                                  "run": name}, **extra_cfg})
                rows.append({"sweep": sweep.name, "model": sc.model_label, "swept": case.swept, "x": case.x,
                             "planner": label, "reward_function": sc.reward, "trials": tr.rewards.shape[0],
                             "steps": T, "seed": seed, "mean_total_reward": tr.mean_total_reward,
                             "sem": tr.sem_total_reward, "ms_per_step": tr.ms_per_step,
                             "logs": str(rec) if rec else "", "oracle_params": bool(oracle_params)})
                if out is not None:
                    _write_csv(Path(out) / f"{name}.csv", rows)
    return rows


def _case_scenario(case, filter: str | None, param_form: str | None,
                   filter_options: Mapping[str, Any] | None = None) -> Scenario:
    """The case's scenario with a sweep-wide filter, its options and parameter form applied (None: the case's
    own)."""
    sc = case.scenario
    if filter is not None:
        sc = sc.replace(filter=filter, **({} if filter_options is None else {"filter_options": dict(filter_options)}))
    elif filter_options is not None:
        sc = sc.replace(filter_options={**dict(sc.filter_options), **dict(filter_options)})
    if param_form is not None:
        sc = sc.replace(model_options={**dict(sc.model_options), "param_form": param_form})
    return sc


def _run_sweep_on(executor, sweep: Sweep, *, trials, steps, seed, out, in_flight, record, progress,
                  run_name, filter=None, param_form=None, planner_options=None,
                  oracle_params=False, filter_options=None) -> list[dict]:
    """run_sweep through an executor: one task per (case, planner), rows aggregated from its trials."""
    from .executors import PlannerSpec, Task
    from .recording.writer import default_runs_dir, run_folder_name

    name = run_name or run_folder_name(f"sweep-{sweep.name}", "all", seed=seed)
    root = Path(record) if not isinstance(record, bool) else (Path(out) if out is not None else default_runs_dir())
    folder = root / name
    tasks, meta = [], []
    for ci, case in enumerate(sweep.cases):
        sc = _case_scenario(case, filter, param_form, filter_options)
        preset = preset_for(sc.make_model())
        for pname in sweep.planners:
            for n in (sweep.iterations if pname == "mcts" else (None,)):
                if pname == "mcts":
                    n_eff = n or preset.dpw.n_iterations
                    label = f"mcts n={n_eff}"
                else:
                    n_eff, label = None, pname
                po = dict((planner_options or {}).get(pname, {}))
                spec = PlannerSpec(label, pname, iterations=n_eff, in_flight=in_flight,
                                   dpw=po if pname == "mcts" else {}, mpc=po if pname == "mpc" else {},
                                   options=po if pname not in ("mcts", "mpc") else {},
                                   oracle_params=oracle_params)
                tag = f"{ci:02d}_{case.swept}={case.x:g}_{label.replace(' ', '')}"
                B = trials or sc.trials
                tasks.append(Task(tag, sweep.name, ci, case.swept, case.x, sc, spec, tuple(range(B)), seed,
                                  steps or sc.steps))
                meta.append((sc, label, tag))
    results = executor.run(tasks, folder, progress=(lambda i, k, t, sec: progress(
        f"{sweep.name}: {t.swept}={t.x:g} {t.spec.label} ({i}/{k}, {sec:.1f} s)")) if progress else None)
    rows = []
    for (sc, label, tag), trial_rows in zip(meta, results):
        tot = torch.tensor([r["total_reward"] for r in trial_rows], dtype=torch.float64)
        n = tot.numel()
        rows.append({"sweep": sweep.name, "model": sc.model_label, "swept": trial_rows[0]["swept"],
                     "x": trial_rows[0]["x"], "planner": label, "reward_function": sc.reward, "trials": n,
                     "steps": trial_rows[0]["steps"], "seed": seed, "mean_total_reward": float(tot.mean()),
                     "sem": float(tot.std() / math.sqrt(n)) if n > 1 else math.nan,
                     "ms_per_step": trial_rows[0]["ms_per_step"], "logs": str(folder / tag),
                     "oracle_params": bool(oracle_params)})
    if out is not None and rows:
        _write_csv(Path(out) / f"{name}.csv", rows)
    return rows


def _write_csv(path: Path, rows: list[dict]) -> None:
    from .atomic import atomic_open

    with atomic_open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
