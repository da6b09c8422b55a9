"""The quick start's closed loop: MCTS-DPW against certainty-equivalent MPC on paired 1D trials, logged to
MCAP, compared with paired statistics and drawn as one figure (``torchbamdp demo``).

Both planners run :func:`~torchbamdp.simulate` with the same seed, so trial i of one meets the same true mass,
initial state and noise sequence as trial i of the other (a paired comparison). MCTS-DPW is
``make_planner("mcts")`` (the paper's 1D preset) with fewer simulations per step than the paper's n = 2000, so
that the whole demo runs eagerly (no compilation) in well under a minute on two cores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

__all__ = ["DemoConfig", "DemoResult", "run_demo", "PLANNER_LABELS"]

PLANNER_LABELS = {"mpc": "MPC", "mcts": "MCTS-DPW"}
"""Display names of the demo's planners, in the order they run."""


@dataclass(frozen=True)
class DemoConfig:
    """Settings of :func:`run_demo`.

    Attributes:
        trials: paired trials (B). Default 4.
        steps: closed-loop steps per trial (T). Default 30 (3 s at dt = 0.1; the filter pins the mass
            within ~10 steps).
        iterations: MCTS-DPW simulations per step (n). Default 400 (the paper: 2000); the simulations in
            flight follow the library's default (``planners.factory.default_in_flight``: 20 at n = 400).
        process_noise: process noise sigma on (v, p). Default 0.1.
        seed: seed of the paired environment noise and of the planners. Default 0.
    """

    trials: int = 4
    steps: int = 30
    iterations: int = 400
    process_noise: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("trials", "steps", "iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"DemoConfig.{name}: expected an integer >= 1, got {v!r}")
        pn = self.process_noise
        if isinstance(pn, bool) or not isinstance(pn, (int, float)) or not math.isfinite(pn) or pn < 0:
            raise ValueError(f"DemoConfig.process_noise: expected a finite number >= 0, got {pn!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise ValueError(f"DemoConfig.seed: expected an integer in [0, 2**63 - 1], got {self.seed!r}")


@dataclass(frozen=True)
class DemoResult:
    """What :func:`run_demo` measured (per-planner entries keyed ``"mpc"`` and ``"mcts"``).

    Attributes:
        config: the settings.
        totals: planner -> (B,) total true-state reward of each trial (numpy float64).
        true_mass: (B,) each trial's true mass.
        mass_mean, mass_std: planner -> (B,) the filter's mass estimate and its std after the last step
            (physical mass, ``Model.physical_params``).
        paired: :class:`~torchbamdp.analysis.PairedStats` of MCTS-DPW - MPC (None for one trial).
        folder: the run's log folder (``mpc/`` and ``mcts/`` below it), None when not recording.
        log_paths: planner -> the MCAP files (one per trial).
        figure: the PNG of trial 0, None when not recording.
        seconds: planner -> wall time of its closed loop; ``"prepare"``: the warm-up (numba kernels, solver).
        planner_configs: planner -> its ``config_dict()``.
    """

    config: DemoConfig
    totals: dict
    true_mass: object
    mass_mean: dict
    mass_std: dict
    paired: object
    folder: Path | None
    log_paths: dict = field(default_factory=dict)
    figure: Path | None = None
    seconds: dict = field(default_factory=dict)
    planner_configs: dict = field(default_factory=dict)

    def better_counts(self) -> tuple[int, int, int]:
        """(trials where MCTS-DPW collected more, where MPC did, ties)."""
        a, b = self.totals["mcts"], self.totals["mpc"]
        return int((a > b).sum()), int((b > a).sum()), int((a == b).sum())

    def report(self) -> str:
        """The demo's printed table: per trial, the true mass, both totals and final mass estimates; then the
        paired comparison."""
        lines = [f"{'trial':>5} {'true mass':>9} {'MPC total':>11} {'MCTS total':>11} "
                 f"{'MPC mass est.':>15} {'MCTS mass est.':>15}  better"]
        for i in range(len(self.true_mass)):
            a, b = self.totals["mcts"][i], self.totals["mpc"][i]
            better = "MCTS" if a > b else ("MPC" if b > a else "tie")
            lines.append(f"{i:>5} {self.true_mass[i]:>9.3f} {b:>11.1f} {a:>11.1f} "
                         f"{self.mass_mean['mpc'][i]:>7.3f} +- {self.mass_std['mpc'][i]:<5.3f}"
                         f"{self.mass_mean['mcts'][i]:>7.3f} +- {self.mass_std['mcts'][i]:<5.3f}  {better}")
        n = len(self.true_mass)
        for key in ("mpc", "mcts"):
            t = self.totals[key]
            se = f" +- {t.std(ddof=1) / math.sqrt(n):.1f} (SE)" if n > 1 else ""
            lines.append(f"{PLANNER_LABELS[key]:>8}: mean total reward {t.mean():.1f}{se}")
        wins, losses, ties = self.better_counts()
        p = self.paired
        if p is not None:
            pv = "n/a" if math.isnan(p.p_value) else f"{p.p_value:.3g}"
            lines.append(f"MCTS-DPW - MPC: {p.diff:+.1f} +- {p.se:.1f} per trial (paired, SE; t-test p = {pv}, "
                         f"bootstrap 95% CI [{p.ci_low:+.1f}, {p.ci_high:+.1f}])")
        else:
            d = float(self.totals["mcts"][0] - self.totals["mpc"][0])
            lines.append(f"MCTS-DPW - MPC: {d:+.1f} (one trial: no standard error)")
        lines.append(f"MCTS-DPW collected more reward in {wins} of {n} trials, MPC in {losses}"
                     + (f", {ties} ties" if ties else ""))
        return "\n".join(lines)


def _planners(model, flt, cfg: DemoConfig):
    from .experiments import make_planner

    return {"mpc": make_planner("mpc", model),
            "mcts": make_planner("mcts", model, iterations=cfg.iterations, filter=flt)}


def run_demo(config: DemoConfig | None = None, *, out: str | Path | None = None, record: bool = True,
             on_progress: Callable[[str, int, int], None] | None = None,
             on_message: Callable[[str], None] | None = None) -> DemoResult:
    """Run the demo: a warm-up, then MPC and MCTS-DPW on the same paired trials of the 1D scenario.

    Args:
        config: the settings (default :class:`DemoConfig`).
        out: folder under which the run's log folder is created (default
            :func:`~torchbamdp.recording.default_runs_dir`).
        record: write the MCAP logs and the figure (False: nothing is written).
        on_progress: ``on_progress(planner, done, total)`` before a planner's first step (done 0) and after each
            closed-loop step (progress bars).
        on_message: one-line progress messages (the warm-up); default: none.

    MCTS-DPW runs eagerly unless ``TORCHBAMDP_COMPILE=1`` is set in the environment (the CLI's ``demo`` leaves
    an explicit setting alone): a run this small does not pay for minutes of compilation.
    """
    import time

    import numpy as np
    import torch

    from .analysis import paired_difference
    from .scenarios import default_scenario
    from .simulation import simulate

    cfg = config or DemoConfig()
    say = on_message or (lambda text: None)
    sc = default_scenario().replace(process_noise_std=float(cfg.process_noise))
    model = sc.make_model()
    flt = sc.make_filter(model)
    seconds: dict[str, float] = {}

    # The first plan on a machine compiles the numba kernels (descent, few-row filter loops; cached on disk)
    # and builds the MPC's problem: done here on one throw-away trial so the progress bars measure steps.
    t0 = time.perf_counter()
    say("preparing the planners on one throw-away trial (numba kernels: compiled once per machine and cached on "
        "disk, ~10-20 s the first time)")
    planners = _planners(model, flt, cfg)  # (a plan depends only on its belief, seed and row: reusing is safe)
    for pl in planners.values():
        simulate(sc, pl, trials=1, steps=1, seed=cfg.seed, filter=flt, record=False)
    seconds["prepare"] = time.perf_counter() - t0
    say(f"prepared in {seconds['prepare']:.1f} s")

    folder = None
    if record:
        from .recording.writer import default_runs_dir, run_folder_name

        root = Path(out) if out is not None else default_runs_dir()
        folder = root / run_folder_name(sc.model_label, "demo", seed=cfg.seed)
        folder.mkdir(parents=True, exist_ok=False)

    trajs, configs = {}, {}
    for name, pl in planners.items():
        step_cb = None
        if on_progress is not None:
            on_progress(name, 0, cfg.steps)
            step_cb = lambda t, rec, _n=name: on_progress(_n, t + 1, cfg.steps)  # noqa: E731
        t0 = time.perf_counter()
        trajs[name] = simulate(sc, pl, trials=cfg.trials, steps=cfg.steps, seed=cfg.seed, filter=flt,
                               planner_name=name, on_step=step_cb,
                               record=(folder / name) if folder is not None else False,
                               extra_config={"demo": {"iterations": cfg.iterations}})
        seconds[name] = time.perf_counter() - t0
        configs[name] = pl.config_dict()

    totals = {k: tr.total_reward.detach().cpu().numpy().astype(np.float64) for k, tr in trajs.items()}
    any_tr = trajs["mpc"]
    s0 = any_tr.states[:, 0]
    true_m = model.physical_params(s0, torch.zeros(s0.shape[0], s0.shape[1], s0.shape[1], dtype=s0.dtype))[0]
    mass_mean, mass_std = {}, {}
    for k, tr in trajs.items():
        pm, ps = model.physical_params(tr.means[:, -1], tr.covs[:, -1])
        mass_mean[k], mass_std[k] = pm[:, 0].numpy().copy(), ps[:, 0].numpy().copy()
    paired = paired_difference(totals["mcts"], totals["mpc"]) if cfg.trials > 1 else None

    figure = None
    if folder is not None:
        figure = _figure(trajs, folder, true_mass=float(true_m[0, 0]))
    return DemoResult(config=cfg, totals=totals, true_mass=true_m[:, 0].numpy().copy(), mass_mean=mass_mean,
                      mass_std=mass_std, paired=paired, folder=folder,
                      log_paths={k: [Path(p) for p in tr.log_paths] for k, tr in trajs.items()},
                      figure=figure, seconds=seconds, planner_configs=configs)


def _figure(trajs: dict, folder: Path, *, true_mass: float) -> Path:
    """Trial 0 of both planners from their logs (``plots.profile_figure``: position, velocity, force, mass
    estimate +- 1 std against the truth), written as ``<folder>/trial0.png``."""
    from .plots import profile_figure
    from .recording import read_run

    logs = [read_run(tr.log_paths[0]) for tr in trajs.values()]
    fig = profile_figure(logs)
    fig.suptitle(f"trial 0: MPC and MCTS-DPW, true mass {true_mass:.3f}", fontsize=9)
    fig.tight_layout()
    path = folder / "trial0.png"
    from .atomic import atomic_savefig

    return atomic_savefig(fig, path)
