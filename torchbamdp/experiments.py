"""The paper's experiments as data: named sweeps, planner construction, and a sweep runner writing CSV."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from .models.base import Model
from .planners.dpw_config import DPWConfig
from .planners.mcts_dpw import MCTSDPW
from .planners.mpc import MPC, MPCConfig
from .planners.rollout import PositionController
from .scenarios import Scenario, default_scenario
from .simulation import Trajectory, simulate

__all__ = ["PLANNERS", "make_planner", "Case", "Sweep", "SWEEPS", "run_sweep", "load_sweep"]

PLANNERS = ("mcts", "mpc", "rollout")


def make_planner(name: str, model: Model, *, iterations: int | None = None, in_flight: int | None = None,
                 filter: Any = None, **dpw_changes) -> Any:
    """A planner by name for ``model``, with the paper's preset for the model (Table I).

    ``mcts``: :class:`MCTSDPW` with ``DPWConfig.paper_1d()`` or ``paper_planar()``; ``iterations`` overrides n,
    ``in_flight`` sets ``simulations_in_flight`` (default: max(1, n // 20), the batched mode; 1 is exact).
    ``mpc``: :class:`MPC` (horizon 20). ``rollout``: the roll-out position controller alone.
    ``filter``: the filter of the planner's belief MDP G (MCTS; default ``EKF(model)``); pass the run's
    filter (``scenario.make_filter(model)``) so that one filter makes every belief update of a run.
    """
    planar = model.u_dim > 1
    if name == "mcts":
        cfg = DPWConfig.paper_planar() if planar else DPWConfig.paper_1d()
        n = iterations or cfg.n_iterations
        w = in_flight if in_flight is not None else max(1, n // 20)
        return MCTSDPW(model, cfg.replace(n_iterations=n, simulations_in_flight=w, **dpw_changes), filter=filter)
    if name == "mpc":
        return MPC(model, MPCConfig(fallback_gain=8.0 if planar else 4.0))
    if name == "rollout":
        return PositionController(model, 8.0 if planar else 4.0)
    raise ValueError(f"planner: expected one of {PLANNERS}, got {name!r}")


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
    # Fig. process1D: sigma on a log axis
    "1d-process-noise": lambda: _noise_sweep("1d-process-noise", "double-integrator",
                                             [0.1 ** 1.5, 0.1, 0.1 ** 0.5, 1.0, 5 ** 0.5]),
    # Fig. mass1D: process noise variance 3.0, initial mass std swept
    "1d-mass-uncertainty": lambda: _mass_sweep("1d-mass-uncertainty", "double-integrator",
                                               [0.1, 0.3, 1.0, 3.0, 10.0, 30.0], 3.0),
    # Fig. rewardcomp: process noise variance 1.0, initial mass variance 10, L1 and L2
    "1d-l1-vs-l2": lambda: Sweep("1d-l1-vs-l2", tuple(
        Case(default_scenario().replace(process_noise_std=1.0, reward=r), "reward_function", i)
        for i, r in enumerate(("l1", "l2")))),
    "pm-process-noise": lambda: _noise_sweep("pm-process-noise", "planar-manipulation",
                                             [0.01, 0.1 ** 1.5, 0.1, 0.1 ** 0.5, 1.0, 5 ** 0.5],
                                             iterations=(10, 100)),
    "pm-mass-uncertainty": lambda: _mass_sweep("pm-mass-uncertainty", "planar-manipulation",
                                               [0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0], 1.0, iterations=(10, 100)),
}


def load_sweep(name_or_file: str) -> Sweep:
    """A named sweep, or a JSON file ``{"name", "base": {Scenario fields}, "swept": field, "values": [...],
    "planners": [...], "iterations": [...]}``. ``swept`` may be any Scenario field or ``initial_mass_std``."""
    if name_or_file in SWEEPS:
        return SWEEPS[name_or_file]()
    path = Path(name_or_file)
    if not path.is_file():
        raise ValueError(f"sweep: expected one of {sorted(SWEEPS)} or a readable JSON file, got {name_or_file!r}")
    try:
        spec = json.loads(path.read_text())
        base = Scenario(**spec.get("base", {}))
        swept = spec["swept"]
        values = spec["values"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"sweep file {str(path)!r}: {e}") from None
    cases = []
    for v in values:
        sc = base.with_mass_std(float(v)) if swept == "initial_mass_std" else base.replace(**{swept: v})
        cases.append(Case(sc, swept, float(v) if isinstance(v, (int, float)) else len(cases)))
    planners = tuple(spec.get("planners", ("mpc", "mcts")))
    for p in planners:
        if p not in PLANNERS:
            raise ValueError(f"sweep file {str(path)!r}: planner {p!r} not in {PLANNERS}")
    return Sweep(spec.get("name", path.stem), tuple(cases), planners, tuple(spec.get("iterations", [None])))


def run_sweep(sweep: Sweep, *, trials: int | None = None, steps: int | None = None, seed: int = 0,
              out: Path | None = None, in_flight: int | None = None, record: bool | Path = True,
              progress: Callable[[str], None] | None = None, filter: str | None = None,
              param_form: str | None = None) -> list[dict]:
    """Run every case with every planner on the same seed; return (and write as CSV) the result rows.

    ``filter`` (``"ekf"``, ``"iekf"``, ``"ukf"``) and ``param_form`` (``"mass"``, ``"inverse"``) override the
    cases' scenarios; the scenario's filter makes every belief update (closed loop and the planner's G).

    With ``record`` (default) every run is logged to MCAP under one folder per sweep (``out`` or
    ``default_runs_dir()``): ``<sweep folder>/<case index>_<swept>=<x>_<planner>/trial_NNN.mcap``.
    """
    rows = []
    folder = None
    if record is not False:
        from .recording.writer import default_runs_dir, run_folder_name

        root = Path(record) if not isinstance(record, bool) else (Path(out) if out is not None else default_runs_dir())
        folder = root / run_folder_name(f"sweep-{sweep.name}", "all", seed=seed)
    for ci, case in enumerate(sweep.cases):
        sc = case.scenario
        if filter is not None:
            sc = sc.replace(filter=filter)
        if param_form is not None:
            sc = sc.replace(model_options={**dict(sc.model_options), "param_form": param_form})
        model = sc.make_model()
        flt = sc.make_filter(model)
        for pname in sweep.planners:
            for n in (sweep.iterations if pname == "mcts" else (None,)):
                planner = make_planner(pname, model, iterations=n, in_flight=in_flight, filter=flt)
                label = pname if pname != "mcts" else f"mcts n={planner.config.n_iterations}"
                if progress:
                    progress(f"{sweep.name}: {case.swept}={case.x:g} {label}")
                tag = f"{ci:02d}_{case.swept}={case.x:g}_{label.replace(' ', '')}"
                rec = False if folder is None else folder / tag
                tr: Trajectory = simulate(sc, planner, trials=trials or sc.trials, steps=steps or sc.steps, filter=flt,
                                          generator=torch.Generator().manual_seed(seed), record=rec, seed=seed,
                                          planner_name=label,
                                          extra_config={"sweep": {"name": sweep.name, "swept": case.swept,
                                                                  "x": case.x, "planner": label}})
                rows.append({"sweep": sweep.name, "model": sc.model, "swept": case.swept, "x": case.x,
                             "planner": label, "reward_function": sc.reward, "trials": tr.rewards.shape[0],
                             "mean_total_reward": tr.mean_total_reward, "sem": tr.sem_total_reward,
                             "ms_per_step": tr.ms_per_step, "logs": str(rec) if rec else ""})
                if out is not None:
                    _write_csv(out / f"{sweep.name}.csv", rows)
    return rows


def _write_csv(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)
