"""``torchbamdp reproduce``: the paper's five experiments, the discrepancy ablations and the value-of-information
grid as named experiments; a resumable runner over an executor; CSVs, figures and ``report.md`` with paired
statistics.

Layout of the output folder ``DIR``::

    DIR/manifest.json                 settings of the run (a resumed run must use the same ones)
    DIR/logs/<experiment>/<case>/<planner>/trials_AAA-BBB/   one task: trial_NNN.mcap + rows.json
    DIR/<experiment>_trials.csv       one row per trial (total reward, log file, timing)
    DIR/<experiment>.csv              one row per (case, planner): mean +- SE, the paper's value, ratio
    DIR/<experiment>_paired.csv       one row per (case, comparison): paired difference, SE, 95% CI, p
    DIR/figures/<experiment>.png/.pdf ours solid with standard errors, the paper's values dashed
    DIR/report.md                     all tables, run times, versions, git revision, command

Every planner of an experiment runs on the same seed and trial ids, so trial i of MCTS and trial i of MPC
meet the same true mass and the same noise: differences are paired.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import math
import platform
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from .atomic import OutputError, atomic_open, atomic_write
from .paper import PAPER_STEPS, PAPER_X
from .plots import format_p as _p
from .executors import PARTIAL, Executor, LocalExecutor, PlannerSpec, Task, done_rows

__all__ = ["Experiment", "EXPERIMENTS", "PAPER_EXPERIMENTS", "ABLATIONS", "VOI", "INFORMATION", "GROUPS", "experiment",
           "build_tasks", "reproduce", "with_planner_options", "write_outputs", "render_report", "summarize_rows", "paired_rows"]

PAPER_EXPERIMENTS = ("1d-process-noise", "1d-mass-uncertainty", "1d-l1-vs-l2", "pm-process-noise",
                     "pm-mass-uncertainty")
ABLATIONS = "ablations"
VOI = "value-of-information"


@dataclass(frozen=True)
class Case:
    """One point of an experiment: the scenario and the swept value (``extra``: grid coordinates)."""

    scenario: Any
    swept: str
    x: float
    label: str = ""
    extra: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Experiment:
    """A named experiment: cases x planner variants on paired seeds, and the comparisons to report.

    Attributes:
        name: e.g. ``"1d-process-noise"``.
        figure: the paper's figure label (``"process1D"``) or ``""`` for experiments beyond the paper.
        title: one line for the report.
        cases: the cases.
        planners: the planner variants.
        comparisons: (A label, B label) pairs reported as paired differences A - B.
        kind: ``"line"`` (reward against a log-scaled x), ``"bar"`` (categorical x) or ``"heatmap"``.
        xlabel: the swept variable's name on the figure.
        note: what the reader must know (departures from the paper's text, quirks).
        grid: for ``kind="heatmap"``: the keys of ``Case.extra`` laid out as (panel row, panel column, y, x);
            a panel key may be None (one row or one column of panels).
    """

    name: str
    figure: str
    title: str
    cases: tuple[Case, ...]
    planners: tuple[PlannerSpec, ...]
    comparisons: tuple[tuple[str, str], ...]
    kind: str = "line"
    xlabel: str = ""
    note: str = ""
    grid: tuple = (None, "measurement_noise_std", "u_max", "initial_mass_std")


# ----- the catalogue ---------------------------------------------------------------------------------------

_S1, _M1, _S2, _M2 = (PAPER_X[k] for k in ("process1D", "mass1D", "process2D", "mass2D"))  # the paper's x values


def _mpc(label="MPC", **kw) -> PlannerSpec:
    return PlannerSpec(label, "mpc", paper_label="MPC" if label == "MPC" else None, **kw)


def _mcts(n: int, label: str | None = None, *, paper: bool = True, **kw) -> PlannerSpec:
    lab = label or f"MCTS n={n}"
    return PlannerSpec(lab, "mcts", iterations=n, paper_label=f"MCTS n={n}" if paper and label is None else None,
                       **kw)


def _paper_1d():
    """The paper's literal 1D setting: ``Scenario()`` (EKF on the mass m). The library's
    ``default_scenario()`` estimates 1/m instead (a consistent filter, docs/results.md), which the paper did
    not do."""
    from .scenarios import Scenario

    return Scenario()


def _paper_experiments() -> dict[str, Experiment]:
    from .scenarios import default_scenario

    d1 = _paper_1d()
    d2 = default_scenario("planar-manipulation")
    p1 = (_mpc(), _mcts(2000))
    p2 = (_mpc(), _mcts(10), _mcts(100))
    c1 = (("MCTS n=2000", "MPC"),)
    c2 = (("MCTS n=10", "MPC"), ("MCTS n=100", "MPC"))
    return {
        "1d-process-noise": Experiment(
            "1d-process-noise", "process1D", "1D double integrator, process noise sigma swept (Fig. process1D)",
            tuple(Case(d1.replace(process_noise_std=s), "process_noise_std", s) for s in _S1), p1, c1,
            xlabel="process noise sigma"),
        "1d-mass-uncertainty": Experiment(
            "1d-mass-uncertainty", "mass1D",
            "1D double integrator, initial mass std swept at process noise variance 3.0 (Fig. mass1D)",
            tuple(Case(d1.replace(process_noise_std=math.sqrt(3.0)).with_mass_std(s), "initial_mass_std", s)
                  for s in _M1), p1, c1, xlabel="initial mass std",
            note="The text says process noise variance 3.0 (used here); the paper's MPC and MCTS values at "
                 "mass std sqrt(10) equal its Fig. process1D values at sigma sqrt(5) digit for digit, so the "
                 "figure may have been made at variance 5."),
        "1d-l1-vs-l2": Experiment(
            "1d-l1-vs-l2", "rewardcomp", "1D, L1 against L2 reward, process noise variance 1, mass variance 10 "
                                         "(Fig. rewardcomp)",
            tuple(Case(d1.replace(process_noise_std=1.0, reward=r), "reward_function", float(i), label=r)
                  for i, r in enumerate(("l1", "l2"))), p1, c1, kind="bar", xlabel="reward"),
        "pm-process-noise": Experiment(
            "pm-process-noise", "process2D", "Planar manipulation, process noise sigma swept (Fig. process2D)",
            tuple(Case(d2.replace(process_noise_std=s), "process_noise_std", s) for s in _S2), p2, c2,
            xlabel="process noise sigma",
            note="The planar initial state and priors are not given in the paper (ours: docs/models.md); the "
                 "planar EKF with zero measurement noise is overconfident (docs/results.md)."),
        "pm-mass-uncertainty": Experiment(
            "pm-mass-uncertainty", "mass2D",
            "Planar manipulation, initial mass std swept at process noise std 0.1 (Fig. mass2D)",
            tuple(Case(d2.replace(process_noise_std=0.1).with_mass_std(s), "initial_mass_std", s) for s in _M2),
            p2, c2, xlabel="initial mass std",
            note="Only the mass's prior std is swept; the other four parameters keep the default priors."),
    }


def _ablations() -> Experiment:
    d1 = _paper_1d()
    specs = (
        _mpc(),
        _mpc("MPC order=paper", order="paper"),
        _mpc("MPC plans b_form=physical", planner_model_options={"b_form": "physical"}),
        _mpc("MPC swapped x0", mpc={"swap_initial_state": True}),
        _mpc("MPC H=100 + x_H=0", mpc={"horizon": 100, "terminal_constraint": True}),
        _mpc("MPC swapped x0, H=100 + x_H=0",
             mpc={"swap_initial_state": True, "horizon": 100, "terminal_constraint": True}),
        _mcts(2000),
        _mcts(2000, "MCTS n=2000 order=paper", order="paper"),
        _mcts(200, "MCTS n=200"),
    )
    comps = tuple((s.label, "MPC") for s in specs[1:6]) + \
        (("MCTS n=2000 order=paper", "MCTS n=2000"), ("MCTS n=200", "MCTS n=2000"), ("MCTS n=2000", "MPC"),
         ("MCTS n=2000 order=paper", "MPC order=paper"))  # the paper's ranking under its own (literal) order
    return Experiment(
        ABLATIONS, "", "The paper's departures as named ablations, 1D at sigma 0.1 and 1.0",
        tuple(Case(d1.replace(process_noise_std=s), "process_noise_std", s) for s in (0.1, 1.0)), specs, comps,
        kind="bar", xlabel="process noise sigma",
        note="order=paper: Algorithm 1 read literally (the measurement of the state before the action updates "
             "the predicted belief). b_form=physical: MPC plans with B = [dt/m, dt^2/(2m)] (the snapshot's MPC "
             "model) while the system uses the printed [dt/m, (dt/m)^2]. swapped x0 and H=100 + x_H=0: the "
             "snapshot's 1D MPC file (MPCConfig.swap_initial_state, terminal_constraint).")


VOI_MASS_STD = (0.3, 3.0, 10.0)
VOI_U_MAX = (30.0, 100.0, 300.0)
VOI_MEAS_STD = (0.0, 0.3, 1.0)
VOI_ITERATIONS = 200


def _voi() -> Experiment:
    d1 = _paper_1d().replace(process_noise_std=0.1)
    cases = []
    for r in VOI_MEAS_STD:
        for um in VOI_U_MAX:
            for ms in VOI_MASS_STD:
                sc = _cell_scenario(d1, {"measurement_noise_std": r, "u_max": um, "initial_mass_std": ms})
                cases.append(Case(sc, "initial_mass_std", ms, label=f"r={r:g} u_max={um:g} mass std={ms:g}",
                                  extra={"measurement_noise_std": r, "u_max": um, "initial_mass_std": ms}))
    return Experiment(
        VOI, "", "Beyond the paper: where does planning for information pay? (1D, sigma 0.1)", tuple(cases),
        (_mpc(), _mcts(VOI_ITERATIONS, paper=False)), ((f"MCTS n={VOI_ITERATIONS}", "MPC"),), kind="heatmap",
        xlabel="initial mass std",
        note=f"Grid: prior mass std {VOI_MASS_STD} x actuator limit u_max {VOI_U_MAX} x measurement noise std "
             f"{VOI_MEAS_STD}; MCTS n = {VOI_ITERATIONS} (not the paper's 2000, to keep the 27-cell grid "
             "affordable).")


INFO_1D = {"process_noise_std": (0.1, 1.0, math.sqrt(5.0)), "measurement_noise_std": (0.0, 1.0, 3.0),
           "u_max": (30.0, 100.0, 300.0), "initial_mass_std": (1.0, math.sqrt(10.0), 10.0)}
"""The 1D value-of-information map's levels (3^4 cells, every combination)."""

INFO_PLANAR = {"process_noise_std": (0.1, 1.0), "measurement_noise_std": (0.0, 1.0), "u_max": (30.0, 100.0),
               "initial_mass_std": (1.0, 10.0)}
"""The planar map's levels (2^4 cells: a planar closed loop costs ~3x a 1D one)."""

INFO_PLANNER_N = 500
"""MCTS simulations per step in ``information-planners`` (eager: the ablation and the sampled reward have no
compiled steps, and the light-dark default filter is the UKF)."""

INFO_PLANNER_CELLS_1D: tuple = (
    {"process_noise_std": 0.1, "measurement_noise_std": 3.0, "u_max": 30.0, "initial_mass_std": math.sqrt(10.0)},
    {"process_noise_std": math.sqrt(5.0), "measurement_noise_std": 3.0, "u_max": 30.0,
     "initial_mass_std": math.sqrt(10.0)},
)
"""1D cells of the value-of-information map where the planners are compared: the largest VPI of CE-MPC
significant at p < 0.01 (+115 +- 40) and the largest VPI of the map (+3767 +- 1582, p = 0.024) in
``information-1d`` (docs/results.md)."""

INFORMATION = "information"
INFORMATION_EXPERIMENTS = ("information-1d", "information-planar", "information-planners")
"""``--only information`` runs these."""


_CELL_KEYS = ("process_noise_std", "measurement_noise_std", "u_max", "initial_mass_std")
"""The coordinates of a value-of-information cell."""


def _cell_scenario(base, cell: Mapping[str, float]):
    """``base`` at a cell's process noise, measurement noise, actuator limit and prior mass std (the
    :data:`_CELL_KEYS` entries of ``cell`` that it has)."""
    sc = base
    if "process_noise_std" in cell:
        sc = sc.replace(process_noise_std=cell["process_noise_std"])
    sc = sc.replace(measurement_noise_std=cell["measurement_noise_std"],
                    model_options={**dict(sc.model_options), "u_max": cell["u_max"]})
    return sc.with_mass_std(cell["initial_mass_std"])


def _cell_label(cell: Mapping[str, float]) -> str:
    return (f"q={cell['process_noise_std']:.3g} r={cell['measurement_noise_std']:g} u_max={cell['u_max']:g} "
            f"mass std={cell['initial_mass_std']:.3g}")


def expand_names(only: Sequence[str | Experiment]) -> list:
    """``only`` with each group name (:data:`GROUPS`) replaced by its experiments, in order."""
    return [x for n in only for x in (GROUPS.get(n, (n,)) if isinstance(n, str) else (n,))]


def _information_map(name: str, base, levels: Mapping[str, Sequence[float]], model_label: str) -> Experiment:
    """VPI of CE-MPC on every combination of ``levels``: MPC given the true parameters (the oracle bound)
    against MPC that learns them, paired."""
    import itertools

    keys = _CELL_KEYS
    cases = []
    for combo in itertools.product(*(levels[k] for k in keys)):
        cell = dict(zip(keys, combo))
        cases.append(Case(_cell_scenario(base, cell), "initial_mass_std", cell["initial_mass_std"],
                          label=_cell_label(cell), extra=cell))
    return Experiment(
        name, "", f"Beyond the paper: the value of perfect information (VPI) of CE-MPC, {model_label}",
        tuple(cases), (_mpc(), _mpc("MPC oracle", oracle_params=True)), (("MPC oracle", "MPC"),),
        kind="heatmap", xlabel="initial mass std", grid=("process_noise_std", "measurement_noise_std", "u_max",
                                                         "initial_mass_std"),
        note="MPC oracle: the same MPC whose belief holds the true parameters at zero variance at every step "
             "(simulate(oracle_params=True)); the physical state is filtered as usual. Oracle minus learning is "
             "the most that planning to learn could add to this planner. Levels: "
             + "; ".join(f"{k} {tuple(round(v, 3) for v in levels[k])}" for k in keys) + ".")


def _information_planners() -> Experiment:
    """MPC, its oracle and four MCTS variants (the paper's reward at the belief mean or the sampled E_b[R],
    each with and without learning in its search) on the light-dark benchmark and at the 1D map's cells of
    largest VPI."""
    from .scenarios import default_scenario

    ld = default_scenario("light-dark")
    cases = [Case(ld, "case", 0.0, label="light-dark", extra={"model": "light-dark"})]
    base = default_scenario()
    for k, cell in enumerate(INFO_PLANNER_CELLS_1D, start=1):
        cases.append(Case(_cell_scenario(base, cell), "case", float(k), label="1D " + _cell_label(cell),
                          extra={"model": "double-integrator", **cell}))
    n = INFO_PLANNER_N
    mc = lambda label, **dpw: _mcts(n, f"MCTS n={n}{label}", paper=False, dpw=dpw)  # noqa: E731
    planners = (_mpc(), _mpc("MPC oracle", oracle_params=True), mc(""), mc(" no-learn", learn_in_search=False),
                mc(" E[R]", reward_at="sample"), mc(" E[R] no-learn", reward_at="sample", learn_in_search=False))
    m = f"MCTS n={n}"
    comps = (("MPC oracle", "MPC"), (m, "MPC"), (m, f"{m} no-learn"), (f"{m} E[R]", "MPC"),
             (f"{m} E[R]", f"{m} E[R] no-learn"), (f"{m} E[R]", m))
    return Experiment(
        "information-planners", "", "Beyond the paper: belief planners where information pays (light-dark and the "
        "1D map's largest-VPI cells)", tuple(cases), planners, comps, kind="bar", xlabel="case",
        note=f"MCTS: the paper's 1D preset at n = {n}, W = 20, eager. no-learn: the information ablation (the "
             "search's G leaves the parameters' belief as predicted, DPWConfig.learn_in_search=False); E[R]: G "
             "rewards the state it draws from the belief (DPWConfig.reward_at='sample'), not the belief mean. "
             "MPC oracle: MPC with the true parameters (the VPI of MPC).")


def _information_1d() -> Experiment:
    from .scenarios import default_scenario

    return _information_map("information-1d", default_scenario(), INFO_1D, "1D double integrator (EKF on 1/m)")


def _information_planar() -> Experiment:
    from .scenarios import default_scenario

    return _information_map("information-planar", default_scenario("planar-manipulation"), INFO_PLANAR,
                            "planar manipulation")


PLANNERS_EXP = "planners"
#: ``planners``: process noise stds x prior mass stds, MCTS simulations per step (eager, W = 20).
PLANNERS_SIGMAS = (0.1, 0.3, 1.0, 2.2)
PLANNERS_PRIOR_STDS = (1.0, 10 ** 0.5, 10.0)
PLANNERS_N = 500
#: The search that keeps its prior unless it finds better with confidence (docs/results.md, "Search as policy
#: improvement"): policy-centred proposals, the keep-the-prior rule at family-wise level 0.05.
PRIOR_SEARCH = {"action_proposal": "policy_gaussian", "root_action": "prior_unless_better", "root_alpha": 0.05}


def _planners() -> Experiment:
    """Does information pay? MPC, the tuned belief-feedback policy alone, MCTS (the paper's preset, and the search
    around that policy under the keep-the-prior rule) and the information ablation of each belief planner (its
    search's G never learns the parameters), over process noise x prior mass std on the 1D model."""
    from .scenarios import default_scenario

    base = default_scenario()
    cases = []
    for sigma in PLANNERS_SIGMAS:
        for sd in PLANNERS_PRIOR_STDS:
            sc = base.replace(process_noise_std=sigma, param_std=(sd,))
            cases.append(Case(sc, "case", float(len(cases)), label=f"sigma {sigma:g}, prior sd {sd:.3g}",
                              extra={"process_noise_std": sigma, "initial_mass_std": sd}))
    n = PLANNERS_N
    tuned = "tuned-belief-feedback"
    pol = PlannerSpec("policy", "rollout", rollout_gains=tuned)
    prior = _mcts(n, f"MCTS n={n} prior", paper=False, dpw=PRIOR_SEARCH, rollout_gains=tuned)
    no_learn = _mcts(n, f"MCTS n={n} prior no-learn", paper=False, dpw={**PRIOR_SEARCH, "learn_in_search": False},
                     rollout_gains=tuned)
    paper = _mcts(n, f"MCTS n={n}", paper=False)
    paper_nl = _mcts(n, f"MCTS n={n} no-learn", paper=False, dpw={"learn_in_search": False})
    pw = PlannerSpec("PathwiseMPC", "pathwise-mpc", rollout_gains=tuned)
    pw_nl = PlannerSpec("PathwiseMPC no-learn", "pathwise-mpc", rollout_gains=tuned, options={"learn_params": False})
    planners = (_mpc(), pol, paper, paper_nl, prior, no_learn, pw, pw_nl)
    p, m = prior.label, paper.label
    comps = (("policy", "MPC"), (p, "policy"), (p, "MPC"), (p, no_learn.label), (m, "MPC"), (m, paper_nl.label),
             (pw.label, "MPC"), (pw.label, "policy"), (pw.label, pw_nl.label))
    return Experiment(
        PLANNERS_EXP, "", "Beyond the paper: does information pay? Planners and their information ablations (1D)",
        tuple(cases), planners, comps, kind="bar", xlabel="case",
        note=f"1D default_scenario (EKF on 1/m). policy: the belief-feedback roll-out policy tuned at the nearest "
             f"process noise (0.1 or 1.0) run alone; MCTS n={n}: the paper's 1D preset at W = 20, eager; "
             f"prior: policy-centred proposals around that policy, its roll-outs, and the keep-the-prior root rule "
             f"(DPWConfig.root_action='prior_unless_better', root_alpha 0.05); PathwiseMPC: its defaults, offsets on "
             f"that policy; no-learn: the information ablation (DPWConfig.learn_in_search=False, "
             f"PathwiseMPCConfig.learn_params=False): planning-to-learn minus it is the value of planning to learn.")


def experiment(name: str) -> Experiment:
    """A named experiment: one of :data:`PAPER_EXPERIMENTS`, ``"ablations"`` or ``"value-of-information"``."""
    if name in PAPER_EXPERIMENTS:
        return _paper_experiments()[name]
    if name == ABLATIONS:
        return _ablations()
    if name == VOI:
        return _voi()
    if name == "information-1d":
        return _information_1d()
    if name == "information-planar":
        return _information_planar()
    if name == "information-planners":
        return _information_planners()
    if name == PLANNERS_EXP:
        return _planners()
    raise ValueError(f"experiment: expected one of {list(EXPERIMENTS)}, got {name!r}")


EXPERIMENTS = PAPER_EXPERIMENTS + (ABLATIONS, VOI) + INFORMATION_EXPERIMENTS + (PLANNERS_EXP,)

GROUPS = {INFORMATION: INFORMATION_EXPERIMENTS}
"""Names that ``only`` expands to several experiments."""


# ----- quick mode ------------------------------------------------------------------------------------------

QUICK_TRIALS = 3
QUICK_STEPS = 20


def _quick_n(n: int) -> int:
    """Small iteration counts for --quick: 2000 -> 20, 200 -> 20, 100 -> 10, 10 -> 4, run in one wave (the
    cost of a search grows with its number of waves, n / in_flight, more than with n)."""
    return max(4, min(20, n // 10))


def quick(exp: Experiment) -> Experiment:
    """The experiment for ``--quick``: small MCTS iteration counts (labels say so; the paper's values stay
    attached) and, for line figures, every other case plus the last (3-4 points per figure)."""
    specs, rename = [], {}
    for s in exp.planners:
        if s.planner == "mcts" and s.iterations:
            q = _quick_n(s.iterations)
            lab = s.label.replace(f"n={s.iterations}", f"n={q}")
            rename[s.label] = lab
            specs.append(replace(s, label=lab, iterations=q, in_flight=q))
        else:
            specs.append(s)
    comps = tuple((rename.get(a, a), rename.get(b, b)) for a, b in exp.comparisons)
    cases = exp.cases
    if exp.kind == "line":
        keep = sorted(set(range(0, len(cases), 2)) | {len(cases) - 1})
        cases = tuple(cases[i] for i in keep)
    return replace(exp, planners=tuple(specs), comparisons=comps, cases=cases)


# ----- tasks -----------------------------------------------------------------------------------------------

def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "=.-" else "_" for c in text)


def build_tasks(exp: Experiment, *, trials: int, steps: int, seed: int, chunk: int | None = None) -> list[Task]:
    """Every (case, planner, chunk of trials) of ``exp``; chunks are contiguous trial ids."""
    chunk = trials if chunk is None else chunk
    tasks = []
    for ci, case in enumerate(exp.cases):
        cdir = f"{ci:02d}_{_slug(case.label or f'{case.swept}={case.x:.4g}')}"
        for spec in exp.planners:
            for lo in range(0, trials, chunk):
                ids = tuple(range(lo, min(trials, lo + chunk)))
                key = f"logs/{exp.name}/{cdir}/{_slug(spec.label)}/trials_{ids[0]:03d}-{ids[-1]:03d}"
                tasks.append(Task(key, exp.name, ci, case.swept, case.x, case.scenario, spec, ids, seed, steps,
                                  extra=dict(case.extra)))
    return tasks


# ----- statistics tables -----------------------------------------------------------------------------------

def _paper_table():
    from .plots import paper_results

    return paper_results()


def _paper_value(paper, exp: Experiment, case: Case, spec: PlannerSpec) -> tuple[float, float]:
    if paper is None or not exp.figure or spec.paper_label is None:
        return math.nan, math.nan
    part = paper[(paper["figure"] == exp.figure) & (paper["planner"] == spec.paper_label)]
    for _, r in part.iterrows():
        if case.swept == "reward_function":
            if str(r["x"]) == case.label:
                return float(r["mean_total_reward"]), float(r["sem"])
        else:
            try:
                if math.isclose(float(r["x"]), case.x, rel_tol=1e-6):
                    return float(r["mean_total_reward"]), float(r["sem"])
            except ValueError:
                continue
    return math.nan, math.nan


def _by(rows: Sequence[dict], case: int, planner: str) -> list[dict]:
    return sorted((r for r in rows if r["case"] == case and r["planner"] == planner), key=lambda r: r["trial"])


def summarize_rows(exp: Experiment, rows: Sequence[dict], *, paper=None) -> list[dict]:
    """One row per (case, planner): mean +- SE over trials, the paper's value and the ratio ours / paper."""
    from .analysis import mean_sem

    out = []
    for ci, case in enumerate(exp.cases):
        for spec in exp.planners:
            rs = _by(rows, ci, spec.label)
            if not rs:
                continue
            m, se = mean_sem([r["total_reward"] for r in rs])
            pm, pse = _paper_value(paper, exp, case, spec)
            out.append({"experiment": exp.name, "case": ci, "swept": case.swept, "x": case.x,
                        "label": case.label or f"{case.x:.4g}", **dict(case.extra), "planner": spec.label,
                        "trials": len(rs), "mean_total_reward": m, "sem": se, "paper_mean": pm, "paper_sem": pse,
                        "ratio_to_paper": m / pm if pm and math.isfinite(pm) else math.nan,
                        "ms_per_step": float(sorted(r["ms_per_step"] for r in rs)[len(rs) // 2]),
                        "update_failures": sum(r["update_failures"] for r in rs),
                        "mpc_fallbacks": sum(r["mpc_fallbacks"] for r in rs)})
    return out


def paired_rows(exp: Experiment, rows: Sequence[dict], *, seed: int = 0, n_boot: int = 10_000) -> list[dict]:
    """One row per (case, comparison A - B) on the trials both planners ran: paired difference, its SE, a
    bootstrap 95% interval (a ``torch.Generator`` seeded with ``seed`` + case index) and the paired t-test's
    p-value."""
    import torch

    from .analysis import paired_difference

    out = []
    for ci, case in enumerate(exp.cases):
        for a, b in exp.comparisons:
            ra = {r["trial"]: r["total_reward"] for r in _by(rows, ci, a)}
            rb = {r["trial"]: r["total_reward"] for r in _by(rows, ci, b)}
            common = sorted(set(ra) & set(rb))
            if not common:
                continue
            st = paired_difference([ra[t] for t in common], [rb[t] for t in common], n_boot=n_boot,
                                   generator=torch.Generator().manual_seed(seed + ci))
            out.append({"experiment": exp.name, "case": ci, "swept": case.swept, "x": case.x,
                        "label": case.label or f"{case.x:.4g}", **dict(case.extra), "a": a, "b": b, "n": st.n,
                        "mean_a": st.mean_a, "mean_b": st.mean_b, "diff": st.diff, "se": st.se,
                        "ci_low": st.ci_low, "ci_high": st.ci_high, "t": st.t, "p_value": st.p_value})
    return out


# ----- outputs ---------------------------------------------------------------------------------------------

def _write_csv(path: Path, rows: Sequence[dict]) -> None:
    if not rows:
        return
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    with atomic_open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)


def _fmt(v: float, digits: int = 1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}f}"


def _not_comparable(steps: int | None, quick: bool) -> str:
    """Why the ratios to the paper are not comparable ("" when they are)."""
    why = []
    if steps is not None and steps != PAPER_STEPS:
        why.append(f"these trials have {steps} steps, the paper's totals are sums over {PAPER_STEPS} (a total "
                   f"grows with the steps)")
    if quick:
        why.append("--quick runs MCTS with fewer iterations (the n in the labels) and 3 trials: a smoke run, not "
                   "a result")
    return "; ".join(why)


def render_section(exp: Experiment, summary: Sequence[dict], paired: Sequence[dict], *, seconds: float,
                   tasks: int, figure: str | None = None, steps: int | None = None, quick: bool = False) -> str:
    """The report's section for one experiment (markdown). ``steps`` (the trials' length; None: the
    paper's) other than the paper's 100, or ``quick``, marks the ratios ours / paper as not comparable."""
    lines = [f"## {exp.name}" + (f" (Fig. {exp.figure})" if exp.figure else ""), "", exp.title + ".", ""]
    if exp.note:
        lines += [exp.note, ""]
    why = _not_comparable(steps, quick) if exp.figure else ""
    star = "*" if why else ""
    lines += [f"| case | planner | trials | ours mean +- SE | paper mean +- SE | ours / paper{star} | ms per step |",
              "|---|---|---|---|---|---|---|"]
    for r in summary:
        paper = "-" if not math.isfinite(r["paper_mean"]) else f"{_fmt(r['paper_mean'])} +- {_fmt(r['paper_sem'])}"
        ratio = _fmt(r["ratio_to_paper"], 2)
        ratio += star if ratio != "-" else ""
        lines.append(f"| {r['label']} | {r['planner']} | {r['trials']} | {_fmt(r['mean_total_reward'])} +- "
                     f"{_fmt(r['sem'])} | {paper} | {ratio} | {_fmt(r['ms_per_step'], 2)} |")
    if why:
        lines += ["", f"*Not comparable to the paper: {why}."]
    lines += ["", "Paired differences (same trials: same true mass and noise; > 0: A collects more reward):", "",
              "| case | A - B | n | difference +- SE | bootstrap 95% CI | paired t-test p |",
              "|---|---|---|---|---|---|"]
    for r in paired:
        lines.append(f"| {r['label']} | {r['a']} - {r['b']} | {r['n']} | {_fmt(r['diff'])} +- {_fmt(r['se'])} | "
                     f"[{_fmt(r['ci_low'])}, {_fmt(r['ci_high'])}] | {_p(r['p_value'])} |")
    fails = sum(r["update_failures"] for r in summary)
    fbs = sum(r["mpc_fallbacks"] for r in summary)
    lines += ["", f"Run time: {seconds:.1f} s over {tasks} tasks (sum of task wall times). "
                  f"EKF updates flagged (failed: the closed loop continued from the predicted belief; or an innovation "
                  f"above the chi-square 99.9% point): {fails}; MPC fallback actions: {fbs}."]
    if figure:
        lines += ["", f"![{exp.name}]({figure})"]
    return "\n".join(lines) + "\n"


def render_report(sections: Sequence[str], *, settings: Mapping[str, Any], wall_s: float,
                  times: Mapping[str, float], revision: str | None = None) -> str:
    """The whole report: header (command, settings, versions, git revision, run time), then the sections.
    ``revision``: the git revision the run started at (default: the current one)."""
    from .recording.writer import _git_revision, _versions

    vers = dict(_versions())
    for mod in ("scipy", "cvxpy", "pandas", "matplotlib"):
        try:
            vers[mod] = __import__(mod).__version__
        except Exception:  # pragma: no cover - versions are informative only
            pass
    try:
        import ray  # noqa: PLC0415

        vers["ray"] = ray.__version__
    except ImportError:
        pass
    rev = (revision if revision is not None else _git_revision()) or "unknown"
    lines = ["# torchbamdp reproduction report", "",
             f"Command: `{settings.get('command', '')}`", "",
             f"Git revision: `{rev}`; platform: {platform.platform()}, "
             f"{platform.processor() or platform.machine()}.", "",
             "Versions: " + ", ".join(f"{k} {v}" for k, v in sorted(vers.items())), "",
             "Settings: " + ", ".join(f"{k} = {v}" for k, v in settings.items() if k != "command"), ""]
    why = _not_comparable(settings.get("steps"), bool(settings.get("quick")))
    if why:
        lines += [f"**The ratios ours / paper are not comparable** ({why}); the paper's columns are for "
                  f"orientation only.", ""]
    lines += [f"Wall time of this invocation: {wall_s:.1f} s. Time per experiment (sum of task wall times, "
              "including tasks completed by an earlier, resumed invocation):", "",
              "| experiment | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in times.items()]
    lines += ["", "Totals are sums over the steps of R(x_t, u_t) on the true state; mean +- standard error over "
                  "trials; paired differences A - B over the same trials with their SE, a percentile-bootstrap "
                  "95% interval (10000 resamples, torch.Generator seeded per case) and the two-sided paired "
                  "t-test's p-value (scipy.stats.ttest_rel).", ""]
    return "\n".join(lines) + "\n" + "\n".join(sections)


def plot_experiment(exp: Experiment, summary: Sequence[dict], paired: Sequence[dict], out_dir: Path) -> list[Path]:
    """One figure per experiment (:func:`torchbamdp.plots.experiment_figure`): ours solid with SE bars, the
    paper's values dashed, written as PNG and PDF."""
    from .plots import experiment_figure, save_figure

    return save_figure(experiment_figure(exp, summary, paired), out_dir, exp.name)


def write_outputs(out: Path, exp: Experiment, rows: Sequence[dict], *, seed: int = 0,
                  figures: bool = True) -> tuple[list[dict], list[dict], list[Path]]:
    """The experiment's three CSVs and its figure; returns (summary, paired, figure paths)."""
    paper = _paper_table()
    rows = sorted(rows, key=lambda r: (r["case"], [s.label for s in exp.planners].index(r["planner"]), r["trial"]))
    summary = summarize_rows(exp, rows, paper=paper)
    paired = paired_rows(exp, rows, seed=seed)
    _write_csv(out / f"{exp.name}_trials.csv", rows)
    _write_csv(out / f"{exp.name}.csv", summary)
    _write_csv(out / f"{exp.name}_paired.csv", paired)
    figs = plot_experiment(exp, summary, paired, out / "figures") if figures and summary else []
    return summary, paired, figs


# ----- the runner ------------------------------------------------------------------------------------------

def with_planner_options(exp: Experiment, options: Mapping[str, Mapping[str, Any]]) -> Experiment:
    """``exp`` with config fields set on every planner variant of the kinds named in ``options``
    (``{"mcts": {"root_action": "prior_unless_better"}, "mpc": {...}}``). A field the variant sets itself (the
    information ablation's ``learn_in_search``, say) keeps the variant's value, so the experiment's
    comparisons stay what they are.

    Raises:
        ValueError: a planner kind that takes no config fields (``"rollout"``) or is not a planner.
    """
    if not options:
        return exp
    if "rollout" in options:
        raise ValueError(f"planner_options: planner 'rollout' takes no config fields, got {sorted(options['rollout'])}")
    unknown = sorted(set(options) - set(_SPEC_FIELD))
    if unknown:
        raise ValueError(f"planner_options: expected planner kinds from {sorted(_SPEC_FIELD)}, got {unknown}")
    specs = []
    for s in exp.planners:
        extra = options.get(s.planner)
        if not extra:
            specs.append(s)
        else:
            own = _SPEC_FIELD[s.planner]  # the PlannerSpec field that holds this kind's config fields
            specs.append(replace(s, **{own: {**dict(extra), **dict(getattr(s, own))}}))
    return replace(exp, planners=tuple(specs))


#: Where a PlannerSpec keeps the config fields of each planner kind.
_SPEC_FIELD = {"mcts": "dpw", "mpc": "mpc", "pathwise-mpc": "options"}


# ----- one reproduction per output folder ------------------------------------------------------------------

LOCK = "reproduce.lock"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    except OSError:  # pragma: no cover
        return False
    return True


@contextlib.contextmanager
def out_lock(out: Path):
    """Hold ``<out>/reproduce.lock`` (the holder's pid) while a reproduction writes into ``out``: a second
    reproduction into the same folder is refused with a ValueError naming the lock file; the lock of a
    process that no longer runs (killed) is taken over."""
    f = Path(out) / LOCK
    for _ in range(3):
        try:
            fd = os.open(f, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(f.read_text().strip() or "0")
            except (OSError, ValueError):
                pid = 0
            if pid > 0 and pid != os.getpid() and _pid_alive(pid):
                raise ValueError(f"out folder {out}: another reproduction (pid {pid}) is writing into this folder (lock "
                                 f"file {f}); wait for it to end, or use another --out") from None
            with contextlib.suppress(FileNotFoundError):  # stale (a killed run) or unreadable: take it over
                f.unlink()
            continue
        except OSError as e:
            raise OutputError(e.errno, f"{f}: cannot create the lock file ({e.strerror or e})") from None
        with os.fdopen(fd, "w") as fh:
            fh.write(f"{os.getpid()}\n")
        break
    else:  # pragma: no cover - a race lost three times
        raise ValueError(f"out folder {out}: could not take the lock file {f}")
    try:
        yield f
    finally:
        with contextlib.suppress(OSError):
            if f.read_text().strip() == str(os.getpid()):
                f.unlink()


def _check_manifest(out: Path, settings: dict) -> None:
    f = out / "manifest.json"
    keys = ("trials", "steps", "seed", "quick", "chunk", "planner_options")
    if f.is_file():
        old = json.loads(f.read_text())
        for k in keys:
            was = old.get(k, {} if k == "planner_options" else settings[k])
            if was != settings[k]:
                raise ValueError(f"{k}: {out} was started with {k} = {was!r}, this run asks for "
                                 f"{settings[k]!r}; rerun with the same value to resume, or use another --out")
    atomic_write(f, json.dumps({k: settings[k] for k in keys}, indent=1))


def reproduce(out: str | Path, *, trials: int | None = None, steps: int | None = None, quick_mode: bool = False,
              only: Sequence[str | Experiment] | None = None, ablations: bool = False, executor: Executor | None = None,
              seed: int = 0, chunk: int | None = None, figures: bool = True, command: str = "",
              progress: Callable[[str], None] | None = None,
              on_task: Callable[[int, int, Task, float], None] | None = None,
              planner_options: Mapping[str, Mapping[str, Any]] | None = None) -> dict:
    """Run the selected experiments into ``out`` (resumable) and write the CSVs, figures and ``report.md``.

    Args:
        out: the output folder (created; a folder of an earlier, killed run is resumed: tasks whose log
            folders are complete are not run again).
        trials: paired trials per case (default 30, ``quick_mode``: 3).
        steps: steps per trial (default 100, ``quick_mode``: 20).
        quick_mode: 3 trials, 20 steps, small MCTS iteration counts (2000 -> 20, 100 -> 10, 10 -> 4) in one
            wave each, 3-4 cases per line figure: a smoke run of the whole pipeline, not a result.
        only: experiment names or :class:`Experiment` values (default: the paper's five, plus
            ``"ablations"`` with ``ablations``).
        ablations: also run the ablations.
        executor: where tasks run (default :class:`~torchbamdp.executors.LocalExecutor`).
        seed: the environment seed shared by every planner.
        chunk: trials per task (default: all trials of a case in one batched task).
        figures: draw the figures.
        command: the command line, written into the report.
        progress: called with one-line messages (resumption, each finished task).
        on_task: called as ``on_task(done, total, task, seconds)`` after each task (progress bars).
        planner_options: ``{planner: {field: value}}`` config fields for every variant of that planner kind
            (``"mcts"``: :class:`~torchbamdp.planners.DPWConfig`, ``"mpc"``: ``MPCConfig``;
            :func:`with_planner_options`), recorded in the manifest: a folder started with other options is
            refused, not mixed.

    Returns: ``{"report": path, "ran": tasks run now, "skipped": tasks found complete, "seconds": wall time,
    "experiments": {name: {"summary", "paired", "figures", "seconds"}}}``.
    """
    from .recording.writer import _git_revision

    t_start = time.perf_counter()
    revision = _git_revision()
    out = Path(out)
    trials = trials if trials is not None else (QUICK_TRIALS if quick_mode else 30)
    steps = steps if steps is not None else (QUICK_STEPS if quick_mode else 100)
    for name, v in (("trials", trials), ("steps", steps)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise ValueError(f"chunk: expected an integer >= 1, got {chunk!r}")
    chosen = expand_names(only or PAPER_EXPERIMENTS)
    if ablations and ABLATIONS not in chosen:
        chosen.append(ABLATIONS)
    for n in chosen:
        if not isinstance(n, Experiment) and n not in EXPERIMENTS:
            raise ValueError(f"only: expected experiment names from {list(EXPERIMENTS) + list(GROUPS)}, got {n!r}")
    names = [n.name if isinstance(n, Experiment) else n for n in chosen]
    executor = executor or LocalExecutor()
    popts = {k: dict(v) for k, v in (planner_options or {}).items() if v}
    settings = {"trials": trials, "steps": steps, "seed": seed, "quick": quick_mode, "chunk": chunk,
                "executor": executor.name, "experiments": names, "command": command, "planner_options": popts}
    exps = [with_planner_options(n if isinstance(n, Experiment) else experiment(n), popts) for n in chosen]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(e.errno, f"{out}: cannot create the output folder ({e.strerror or e})") from None
    with out_lock(out):
        _check_manifest(out, settings)
        if quick_mode:
            exps = [quick(e) for e in exps]
        all_tasks = {e.name: build_tasks(e, trials=trials, steps=steps, seed=seed, chunk=chunk) for e in exps}
        # stale partial folders of a killed run (the executor's tasks also remove their own)
        logs = out / "logs"
        if logs.is_dir():
            for p in list(logs.rglob(f"*{PARTIAL}*")):
                if p.is_dir() and PARTIAL in p.name:
                    import shutil

                    shutil.rmtree(p, ignore_errors=True)
        todo = [t for ts in all_tasks.values() for t in ts if done_rows(out, t) is None]
        skipped = sum(len(ts) for ts in all_tasks.values()) - len(todo)
        if progress and skipped:
            progress(f"resuming: {skipped} tasks already complete, {len(todo)} to run")

        def prog(i: int, n: int, task: Task, sec: float) -> None:
            if on_task:
                on_task(i, n, task, sec)
            elif progress:
                progress(f"[{i}/{n}] {task.key} ({len(task.trial_ids)} trials, {sec:.1f} s)")

        executor.run(todo, out, progress=prog)
        result: dict[str, Any] = {"ran": len(todo), "skipped": skipped, "experiments": {}}
        sections, times = [], {}
        for e in exps:
            rows = []
            for t in all_tasks[e.name]:
                r = done_rows(out, t)
                if r is None:
                    raise RuntimeError(f"task {t.key} did not complete")  # pragma: no cover - executor contract
                rows += r
            summary, paired, figs = write_outputs(out, e, rows, seed=seed, figures=figures)
            secs = sum({t.key: done_rows(out, t)[0]["task_s"] for t in all_tasks[e.name]}.values())
            times[e.name] = secs
            fig = next((str(p.relative_to(out)) for p in figs if p.suffix == ".png"), None)
            sections.append(render_section(e, summary, paired, seconds=secs, tasks=len(all_tasks[e.name]), figure=fig,
                                           steps=steps, quick=quick_mode))
            result["experiments"][e.name] = {"summary": summary, "paired": paired, "figures": figs, "seconds": secs}
        wall = time.perf_counter() - t_start
        report = render_report(sections, settings=settings, wall_s=wall, times=times, revision=revision)
        atomic_write(out / "report.md", report)
        result["report"] = out / "report.md"
        result["seconds"] = wall
        return result
