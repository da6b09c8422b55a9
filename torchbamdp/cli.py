"""The ``torchbamdp`` command line.

Structure (to add a subcommand, touch only your own rows):

* one ``_<name>_args(parser)`` function that declares the subcommand's options,
* one handler ``_<name>(args) -> int`` here, or a ``"package.module:function"`` string naming a handler
  elsewhere (imported only when that subcommand runs),
* one row in :data:`COMMANDS`: ``"name": (help, args_function, handler)``.

Nothing heavy is imported at module level (no torch, numpy, pandas, mcap, matplotlib, cvxpy): handlers
import what they use, so ``torchbamdp --help`` and ``--version`` stay fast. Errors: raise :class:`UsageError`
(or a ``ValueError`` from the library) for bad input (exit 2, one line); anything else exits 1 with one line
(``TORCHBAMDP_DEBUG=1`` shows the traceback); Ctrl-C / SIGTERM exit 130 after the logs are closed.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Callable

__all__ = ["main", "build_parser", "COMMANDS", "UsageError"]


class UsageError(Exception):
    """Bad input the user can fix: printed as one line ``torchbamdp: error: ...``, exit status 2."""


_UsageError = UsageError  # the older private name

# ----- shared option helpers --------------------------------------------------------------------------------


def _number(name: str, cast, minimum: float, what: str, maximum: float = float("inf")):
    """An argparse type: ``cast(text)``, finite and in [minimum, maximum], else a one-line error naming the
    option."""
    def conv(text: str):
        try:
            v = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} expects {what}, got {text!r}") from None
        if not (minimum <= v <= maximum) or v == float("inf"):
            raise argparse.ArgumentTypeError(f"{name} expects {what}, got {text}")
        return v
    return conv


def _positive_int(name: str, maximum: int = 2**31 - 1):
    return _number(name, int, 1, f"an integer in [1, {maximum}]" if maximum < 2**31 - 1 else "an integer >= 1",
                   maximum)


def _nonneg_float(name: str, maximum: float = 1e8):
    return _number(name, float, 0.0, f"a number in [0, {maximum:g}]", maximum)


_SEED_MAX = 2**63 - 1


def _seed(name: str = "--seed"):
    return _number(name, int, 0, "an integer in [0, 2**63 - 1]", _SEED_MAX)


_PROGRESS: list = []  # open progress bars, closed before any message so that it starts on its own line


def _bar(total: int, desc: str, *, position: int = 0, leave: bool = True, unit: str = "step", note=None,
         first_apart: bool = True):
    """Progress on stderr (:class:`~torchbamdp.progress.Progress`: a tqdm bar with elapsed, ETA and rate that
    leave the first step out, or plain lines without a terminal; ``note``: a compile note); registered so
    messages never share its line."""
    from .progress import Progress

    bar = Progress(total, desc, unit=unit, file=sys.stderr, position=position, leave=leave, note=note,
                   first_apart=first_apart)
    _PROGRESS.append(bar)
    return bar


def _close_bars() -> None:
    while _PROGRESS:
        try:
            _PROGRESS.pop().close()
        except Exception:  # pragma: no cover - a bar that cannot draw any more
            pass


def _message(text: str) -> None:
    """One line on stderr, below any progress bar."""
    if _PROGRESS:
        from tqdm import tqdm

        tqdm.write(text, file=sys.stderr)
    else:
        sys.stderr.write(text + "\n")


def _add_scenario_options(p: argparse.ArgumentParser) -> None:
    """--model, --process-noise, --param-std, --reward: the scenario of ``run`` (and friends)."""
    p.add_argument("--model", default="double-integrator", metavar="NAME|package.module:Class",
                   help="the system: double-integrator, planar-manipulation, light-dark, or your own Model "
                        "subclass or factory as package.module:Class (default double-integrator; see "
                        "docs/scenarios.md)")
    p.add_argument("--process-noise", type=_nonneg_float("--process-noise"), default=None,
                   help="process noise sigma (default: the scenario's, 0.1)")
    p.add_argument("--param-std", type=_nonneg_float("--param-std"), default=None,
                   help="initial standard deviation of the first parameter (the mass; default sqrt(10))")
    p.add_argument("--reward", choices=("l1", "l2"), default=None, help="reward function (default l1)")


def _scenario_from_args(args: argparse.Namespace):
    """The Scenario for --model/--process-noise/--param-std/--reward; errors name the option."""
    from .scenarios import default_scenario

    try:
        sc = default_scenario(args.model)
    except ValueError as e:
        raise UsageError(f"--model: {e}") from None
    for opt, value, change in (("--reward", args.reward, lambda s, v: s.replace(reward=v)),
                               ("--process-noise", args.process_noise,
                                lambda s, v: s.replace(process_noise_std=v)),
                               ("--param-std", args.param_std, lambda s, v: s.with_mass_std(v)),
                               ("--filter", getattr(args, "filter", None), lambda s, v: s.replace(filter=v)),
                               ("--particles", getattr(args, "particles", None), _with_particles),
                               ("--param-form", getattr(args, "param_form", None),
                                lambda s, v: s.replace(model_options={**dict(s.model_options), "param_form": v}))):
        if value is not None:
            try:
                sc = change(sc, value)
            except ValueError as e:
                raise UsageError(f"{opt} {value}: {e}") from None
    return sc


def _with_particles(sc, k: int):
    """The scenario with K particles (``--particles``): only with the particle filter."""
    if sc.filter != "pf":
        raise ValueError(f"needs the particle filter (--filter pf), the filter is {sc.filter!r}")
    return sc.replace(filter_options={**dict(sc.filter_options), "particles": k})


def _filter_options(p: argparse.ArgumentParser) -> None:
    """--filter, --particles, --param-form: the filter of every belief update (closed loop and planner), its
    particles and its coordinates."""
    p.add_argument("--filter", choices=("ekf", "iekf", "ukf", "pf"), default=None,
                   help="filter of every belief update, closed loop and planner (default: the scenario's); pf: the "
                        "particle filter in the closed loop, planners' G on its mean and covariance (EKF)")
    p.add_argument("--particles", type=_number("--particles", int, 2, "an integer >= 2", 2**31 - 1), default=None,
                   help="particles per belief with --filter pf (default 1000)")
    p.add_argument("--param-form", choices=("mass", "inverse"), default=None,
                   help="parameter coordinates of the filter: m or 1/m (and J or 1/J) (default: the scenario's)")


def _out_root(out: str | None):
    """--out as a folder that exists and is writable (created), or a UsageError naming --out."""
    from pathlib import Path

    from .recording.writer import default_runs_dir

    root = Path(out) if out else default_runs_dir()
    try:
        root.mkdir(parents=True, exist_ok=True)
        if not os.access(root, os.W_OK):
            raise PermissionError(13, "not writable")
    except OSError as e:
        raise UsageError(f"--out {root}: cannot create or write the folder ({e.strerror or e})") from None
    return root


# ----- demo -------------------------------------------------------------------------------------------------


def _demo_args(d: argparse.ArgumentParser) -> None:
    d.add_argument("--trials", type=_positive_int("--trials", 10000), default=4,
                   help="paired trials, each planner on the same masses and noise (default 4)")
    d.add_argument("--steps", type=_positive_int("--steps", 100000), default=30,
                   help="closed-loop steps per trial (default 30)")
    d.add_argument("--iterations", type=_positive_int("--iterations", 100000), default=400,
                   help="MCTS-DPW simulations per step (default 400; the paper's 2000 takes ~5x longer)")
    d.add_argument("--process-noise", type=_nonneg_float("--process-noise"), default=0.1,
                   help="process noise sigma on (v, p) (default 0.1)")
    d.add_argument("--seed", type=_seed(), default=0, help="random seed (default 0)")
    d.add_argument("--out", default=None, help="folder under which the demo's log folder is written "
                                                "(default $TORCHBAMDP_RUNS_DIR or ./runs)")
    d.add_argument("--no-record", action="store_true", help="write nothing (no MCAP logs, no figure)")
    d.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")


def _demo(args: argparse.Namespace) -> int:
    """MCTS-DPW against CE-MPC on paired 1D trials: logged, compared, drawn (:mod:`torchbamdp.demo`)."""
    os.environ.setdefault("TORCHBAMDP_COMPILE", "0")  # eager: a run this small does not pay for compiling
    root = None if args.no_record else _out_root(args.out)
    backend = "compiled" if os.environ.get("TORCHBAMDP_COMPILE") == "1" else "eager"
    from .experiments import default_in_flight

    print(f"torchbamdp demo: a point mass in 1D with an unknown mass (prior 5 +- 3.16), the EKF's belief over "
          f"state and mass;\nMCTS-DPW (paper preset, {args.iterations} simulations per step, "
          f"{default_in_flight(args.iterations)} in flight, {backend}) against certainty-equivalent MPC on "
          f"{args.trials} paired trials x {args.steps} steps,\nprocess noise {args.process_noise:g}, seed "
          f"{args.seed}: both planners meet the same true masses and noise.", flush=True)
    import torch

    from .demo import PLANNER_LABELS, DemoConfig, run_demo

    torch.set_num_threads(1)
    cfg = DemoConfig(trials=args.trials, steps=args.steps, iterations=args.iterations,
                     process_noise=args.process_noise, seed=args.seed)
    bars: dict = {}

    def on_progress(name: str, done: int, total: int) -> None:
        bar = bars.get(name)
        if bar is None:
            _close_bars()
            bar = bars[name] = _bar(total, f"{PLANNER_LABELS[name]} x{args.trials}")
        bar.update(done - bar.n)

    res = run_demo(cfg, out=root, record=not args.no_record, on_progress=None if args.no_progress else on_progress,
                   on_message=None if args.no_progress else _message)
    _close_bars()
    print()
    print(res.report())
    secs = ", ".join(f"{PLANNER_LABELS[k]} {res.seconds[k]:.1f} s" for k in ("mpc", "mcts"))
    print(f"closed loops: {secs} (warm-up {res.seconds['prepare']:.1f} s)")
    if res.folder is None:
        print("nothing written (--no-record)")
        return 0
    n_files = sum(len(v) for v in res.log_paths.values())
    print(f"\nlogs:   {res.folder}/  ({n_files} MCAP files: mpc/ and mcts/, one per trial)")
    print(f"figure: {res.figure}  (trial 0: position, velocity, force, mass estimate +- 1 sd against the truth)")
    print("next:")
    for cmd, what in ((f"torchbamdp inspect {res.folder}", "one row per trial: status, reward, planner, seed"),
                      (f"torchbamdp plot {res.folder} --out plots/", "profiles of the logged trials (PNG, PDF)"),
                      ("notebooks/log_analysis.ipynb", "the logs in pandas (in the repository)"),
                      ("docs/results.md", "both planners at the paper's settings, 30 paired trials x 100 steps"),
                      ("torchbamdp run --planner mcts --iterations 2000 --trials 10", "the paper's n, compiled "
                       "(a few minutes of compiling the first time)")):
        print(f"  {cmd:<60}  # {what}")
    return 0


# ----- run --------------------------------------------------------------------------------------------------


def _run_args(r: argparse.ArgumentParser) -> None:
    _add_scenario_options(r)
    r.add_argument("--planner", choices=("mcts", "mpc", "rollout", "pathwise-mpc"), default="mcts",
                   help="mcts: MCTS-DPW with the paper's preset; mpc: certainty-equivalent MPC; rollout: the "
                        "roll-out position controller alone; pathwise-mpc: stochastic MPC by pathwise gradients "
                        "over sampled futures of the belief MDP (default mcts)")
    r.add_argument("--trials", type=_positive_int("--trials"), default=10, help="paired trials (default 10)")
    r.add_argument("--steps", type=_positive_int("--steps"), default=None,
                   help="steps per trial (default: the scenario's, 100; your model's scenario_defaults)")
    r.add_argument("--iterations", type=_positive_int("--iterations"), default=None,
                   help="MCTS iterations per step (default: Table I, 2000 in 1D, 100 planar)")
    r.add_argument("--in-flight", type=_positive_int("--in-flight"), default=None,
                   help="MCTS simulations per tree batched together (default min(n // 20, 20); 1 = MCTS.jl's exact "
                        "one-at-a-time semantics, slower)")
    r.add_argument("--seed", type=_seed(), default=0,
                   help="seed of the paired environment noise and of the planner (default 0)")
    r.add_argument("--out", default=None, help="folder under which the run's MCAP folder is written "
                                                "(default $TORCHBAMDP_RUNS_DIR or ./runs)")
    r.add_argument("--no-record", action="store_true", help="do not write MCAP logs")
    _filter_options(r)
    r.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _add_rollout_gains_option(r)
    _add_planner_options(r)
    r.add_argument("--oracle-params", action="store_true",
                   help="the oracle bound: the planner's belief holds the true parameters at zero variance at every "
                        "step (the physical state is estimated as usual); oracle minus a normal run on the same "
                        "seed is the value of perfect information")
    r.add_argument("--json", action="store_true", help="print one JSON object instead of the table "
                                                       "(progress stays on stderr)")


def _run(args: argparse.Namespace) -> int:
    """One closed-loop experiment: a table (or JSON) of mean total reward and planning time."""
    import json
    import math

    if sys.stderr.isatty():  # at once, before the seconds of importing torch (a terminal only: logs keep theirs)
        steps = "its steps" if args.steps is None else f"{args.steps} steps"
        _message(f"torchbamdp run: {args.planner} on {args.model}, {args.trials} trials x {steps}; loading torch "
                 f"and the model ...")
    import torch

    from .experiments import make_planner
    from .simulation import simulate

    torch.set_num_threads(1)
    sc = _scenario_from_args(args)
    args.steps = sc.steps if args.steps is None else args.steps
    sc = sc.replace(steps=args.steps, trials=args.trials)  # the logged scenario is what runs
    model = sc.make_model()
    flt = sc.make_filter(model)
    if args.rollout_gains is not None and args.planner == "mpc":
        raise UsageError("--rollout-gains: the MPC planner has no roll-out policy; use it with --planner mcts or "
                         "rollout")
    for opt, v in (("--iterations", args.iterations), ("--in-flight", args.in_flight)):
        if v is not None and args.planner != "mcts":
            raise UsageError(f"{opt}: only --planner mcts uses it, got --planner {args.planner}")
    changes = _planner_options(args, [args.planner]).get(args.planner, {})
    if args.rollout_gains is not None and {"rollout_kp", "rollout_kd"} & set(changes):
        raise UsageError("--planner-option rollout_kp/rollout_kd: --rollout-gains already sets the roll-out policy; "
                         "give one of them")
    rollout, gains_cfg = _rollout_gains(args, model)
    try:
        planner = make_planner(args.planner, model, iterations=args.iterations, in_flight=args.in_flight,
                               filter=flt, rollout_policy=rollout, **changes)
    except ValueError as e:
        raise UsageError(f"--planner {args.planner}: {e}") from None
    label = args.planner + ("-oracle" if args.oracle_params else "")
    bar = None

    def progress(t: int, rec: dict) -> None:
        if bar is not None:
            bar.set_postfix_str(f"{rec['plan_time_s'] * 1e3 / args.trials:.1f} ms/trial-step", refresh=False)
            bar.update(1)

    from .simulation import _check_memory, _check_models

    try:
        _check_memory(args.trials, args.steps, model.s_dim)
    except ValueError as e:
        raise UsageError(f"--trials {args.trials} --steps {args.steps}: {e}") from None
    _check_models(model, planner, sc.initial_belief(1))  # before any bar or folder (simulate finds it cached)
    root = None if args.no_record else _out_root(args.out)
    from .progress import compile_note

    bar = None if args.no_progress else _bar(args.steps, f"{label} x{args.trials}",
                                             note=compile_note(args.planner, sc.model_label))
    tr = simulate(sc, planner, trials=args.trials, steps=args.steps, seed=args.seed, planner_name=label, filter=flt,
                  on_step=progress, record=not args.no_record, runs_dir=root,
                  extra_config=gains_cfg, oracle_params=args.oracle_params)
    _close_bars()
    files = [str(p) for p in tr.log_paths]
    summary = {"mean_total_reward": tr.mean_total_reward,
               "sem": None if math.isnan(tr.sem_total_reward) else tr.sem_total_reward,
               "ms_per_step": tr.ms_per_step}
    failed = [(i, st) for i, st in enumerate(tr.status) if st != "complete"]
    for i, st in failed:  # the trial stopped there; its log keeps the steps before
        _message(f"torchbamdp: warning: trial {i} {st} (its log keeps the steps before it)")
    if failed:
        _message(f"torchbamdp: warning: {len(failed)} of {args.trials} trials failed; the mean is over the "
                 f"{args.trials - len(failed)} complete ones")
    if args.json:
        print(json.dumps({"config": tr.config, "total_rewards": tr.total_reward.tolist(), "summary": summary,
                          "files": files, "status": tr.status}))
    else:
        sem = "nan" if summary["sem"] is None else f"{summary['sem']:.1f}"
        name = sc.model_label
        w = max(20, len(name))  # the planning time is per step and trial (the bar's s/step is per batched step)
        print(f"{'model':<{w}} {'planner':<8} {'trials':>6} {'mean total reward':>18} {'sem':>9} {'ms/trial-step':>13}")
        print(f"{name:<{w}} {label:<8} {args.trials:>6} {tr.mean_total_reward:>18.1f} {sem:>9} "
              f"{tr.ms_per_step:>13.2f}")
        if files:
            print(f"logs: {os.path.dirname(files[0])}")
    return 1 if failed else 0


# ----- sweep ------------------------------------------------------------------------------------------------


def _sweep_args(w: argparse.ArgumentParser) -> None:
    w.add_argument("sweep", help="1d-process-noise, 1d-mass-uncertainty, 1d-l1-vs-l2, pm-process-noise, "
                                 "pm-mass-uncertainty, or a JSON file (see torchbamdp.experiments.load_sweep)")
    w.add_argument("--trials", type=_positive_int("--trials"), default=None, help="trials per case (default 30)")
    w.add_argument("--steps", type=_positive_int("--steps"), default=None, help="steps per trial (default 100)")
    w.add_argument("--planners", nargs="+", default=None, metavar="PLANNER",
                   help="the planners to run, from mcts, mpc, rollout, pathwise-mpc (default: the sweep's)")
    w.add_argument("--iterations", type=_positive_int("--iterations"), nargs="+", default=None,
                   help="MCTS iterations per step, one or more values (default: the sweep's, Table I)")
    w.add_argument("--in-flight", type=_positive_int("--in-flight"), default=None,
                   help="MCTS simulations in flight (default min(n // 20, 20))")
    w.add_argument("--seed", type=_seed(), default=0, help="seed (default 0)")
    w.add_argument("--out", default=None, help="folder for the result table (one CSV per sweep run, named like "
                                                "its log folder) and the sweep's MCAP folder (default: no table, "
                                                "logs under $TORCHBAMDP_RUNS_DIR or ./runs)")
    w.add_argument("--no-record", action="store_true", help="do not write MCAP logs")
    _filter_options(w)
    w.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    _add_rollout_gains_option(w)
    _add_planner_options(w)
    w.add_argument("--oracle-params", action="store_true",
                   help="every run with the true parameters at zero variance in the belief (the oracle bound)")
    w.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local (default: this process) or ray: each (case, planner) one Ray task (pip install "
                        "-e '.[ray]'; logs are always written; no per-step progress)")
    w.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")


def _sweep(args: argparse.Namespace) -> int:
    import torch

    from .experiments import load_sweep, run_sweep

    torch.set_num_threads(1)
    try:
        sw = load_sweep(args.sweep)
        if args.iterations is not None:
            sw = sw.replace(iterations=tuple(args.iterations))
        if args.planners is not None:
            sw = sw.replace(planners=tuple(dict.fromkeys(args.planners)))
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.particles is not None and args.filter != "pf":
        raise UsageError(f"--particles {args.particles}: needs the particle filter (--filter pf)")
    popts = _planner_options(args, sw.planners)
    from .recording.writer import run_folder_name

    out = _out_root(args.out) if args.out else None
    if not args.no_record and out is None:
        _out_root(None)
    run_name = run_folder_name(f"sweep-{sw.name}", "all", seed=args.seed)
    n_runs = sw.n_runs
    cases = None if args.no_progress else _bar(n_runs, sw.name, unit="run")
    steps_bar: list = []

    def on_run(label: str, steps: int) -> None:
        if cases is None:
            return
        cases.set_postfix_str(label, refresh=True)
        while steps_bar:
            b = steps_bar.pop()
            _PROGRESS.remove(b)
            b.close()
            cases.update(1)
        from .progress import compile_note

        note = compile_note("mcts", sw.cases[0].scenario.model_label) if "mcts" in label.lower().split() else None
        steps_bar.append(_bar(steps, "  steps", position=1, leave=False, note=note))

    def on_step(t: int, rec: dict) -> None:
        if steps_bar:
            steps_bar[0].update(1)

    executor = None
    if args.executor != "local" or args.address is not None:
        from .executors import make_executor

        executor = make_executor(args.executor, address=args.address)
    rows = run_sweep(sw, trials=args.trials, steps=args.steps, seed=args.seed, out=out, in_flight=args.in_flight,
                     record=not args.no_record, on_run=on_run, on_step=on_step, run_name=run_name,
                     filter=args.filter, param_form=args.param_form,
                     filter_options=None if args.particles is None else {"particles": args.particles},
                     rollout_gains=args.rollout_gains, executor=executor, planner_options=popts,
                     oracle_params=args.oracle_params)
    csv_path = None if out is None else out / f"{run_name}.csv"
    if cases is not None:
        while steps_bar:
            steps_bar.pop().close()
        cases.update(n_runs - cases.n)
    _close_bars()
    print(f"{'swept':<18} {'x':>10} {'planner':<14} {'mean total reward':>18} {'sem':>9} {'ms/trial-step':>13}")
    for r in rows:
        print(f"{r['swept']:<18} {r['x']:>10.4g} {r['planner']:<14} {r['mean_total_reward']:>18.1f} "
              f"{r['sem']:>9.1f} {r['ms_per_step']:>13.2f}")
    if csv_path is not None:
        print(f"table: {csv_path}")
    return 0


# ----- reproduce --------------------------------------------------------------------------------------------


def _reproduce_args(p: argparse.ArgumentParser) -> None:
    from .reproduce import EXPERIMENTS, GROUPS

    p.add_argument("--trials", type=_positive_int("--trials"), default=None,
                   help="paired trials per case (default 30; --quick: 3)")
    p.add_argument("--steps", type=_positive_int("--steps"), default=None,
                   help="steps per trial (default 100; --quick: 20)")
    p.add_argument("--out", default="reproduction",
                   help="output folder (default ./reproduction); the folder of a killed run is resumed")
    p.add_argument("--quick", action="store_true", help="3 trials, 20 steps, small MCTS n, fewer cases: a smoke run")
    p.add_argument("--only", nargs="+", default=None, metavar="EXPERIMENT", choices=EXPERIMENTS + tuple(GROUPS),
                   help=f"run only these: {', '.join(EXPERIMENTS + tuple(GROUPS))} (default: the paper's five; "
                        f"information: the value-of-information maps {', '.join(GROUPS['information'])})")
    p.add_argument("--ablations", action="store_true", help="also run the ablations (1D, sigma 0.1 and 1.0)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local (default: this process) or ray (pip install -e '.[ray]')")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--num-cpus", type=_positive_int("--num-cpus"), default=None,
                   help="CPUs of the local Ray (default: all)")
    p.add_argument("--chunk", type=_positive_int("--chunk"), default=None,
                   help="trials per task (default: all trials of a case; smaller chunks spread over Ray workers)")
    p.add_argument("--seed", type=_seed(), default=0, help="environment seed shared by every planner (default 0)")
    p.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _add_planner_options(p)


def _reproduce(args: argparse.Namespace) -> int:
    from .executors import make_executor
    from .reproduce import reproduce

    popts = _planner_options(args, ["mcts", "mpc"])  # each option to the planner kinds whose config has it
    out = _out_root(args.out)
    if args.executor == "local" and (args.address is not None or args.num_cpus is not None):
        raise UsageError("--address and --num-cpus need --executor ray")
    ex = make_executor(args.executor, address=args.address, num_cpus=args.num_cpus)
    bar: list = []

    def on_task(i: int, n: int, task, seconds: float) -> None:
        if args.no_progress:
            return
        if not bar:
            bar.append(_bar(n, "reproduce", unit="task", first_apart=False))  # made after the first task
        bar[0].set_postfix_str(task.key.removeprefix("logs/"), refresh=False)
        bar[0].update(1)

    from .progress import compile_note

    note = None if args.no_progress else compile_note("mcts", "double-integrator")
    if note is not None:
        _message(f"reproduce: the first MCTS task starts by {note.text}")
    res = reproduce(out, trials=args.trials, steps=args.steps, quick_mode=args.quick, only=args.only,
                    ablations=args.ablations, executor=ex, seed=args.seed, chunk=args.chunk,
                    figures=not args.no_figures, command="torchbamdp " + " ".join(sys.argv[1:]),
                    progress=_message, on_task=on_task, planner_options=popts)
    _close_bars()
    print(f"report: {res['report']} ({res['ran']} tasks run, {res['skipped']} already complete, "
          f"{res['seconds']:.1f} s)")
    return 0


# ----- inspect, plot, recover -------------------------------------------------------------------------------


def _inspect_args(i: argparse.ArgumentParser) -> None:
    i.add_argument("paths", nargs="+", help="MCAP files or folders")
    i.add_argument("--json", action="store_true", help="print JSON (one object per file, with topics and "
                                                       "configuration) instead of the table")
    i.add_argument("--topics", action="store_true", help="add one column per topic (message counts)")


def _inspect(args: argparse.Namespace) -> int:
    import json

    from .recording import LogError, find_logs, inspect_log

    try:
        paths = find_logs(args.paths)
    except LogError as e:
        raise UsageError(str(e)) from None
    infos, bad = [], []
    for p in paths:  # one unreadable file (a full disk, a stray file) does not hide the folder's good logs
        try:
            infos.append(inspect_log(p))
        except LogError as e:
            bad.append(str(e))
    if not infos:
        raise UsageError(bad[0])
    for msg in bad:
        _message(f"torchbamdp: warning: skipped {msg}")
    if args.json:
        print(json.dumps(infos, allow_nan=False, default=str))
        return 0
    import pandas as pd

    rows = []
    for info in infos:
        out, sc, run = info["outcome"], info["config"].get("scenario", {}), info["run"]
        tr = out.get("total_reward")
        row = {"file": info["path"], "status": out.get("status", "unfinished"),
               "steps": out.get("steps", info["topics"].get("/reward", 0)),  # unfinished: complete steps on disk
               "total reward": "-" if tr is None else f"{float(tr):.1f}",
               "model": info["config"].get("model", {}).get("class", sc.get("model")),
               "planner": info["config"].get("planner", {}).get("class"),
               "noise": sc.get("process_noise_std"), "seed": run.get("seed"), "trial": run.get("trial"),
               "sim time [s]": "-" if info["duration_s"] is None else f"{info['duration_s']:.1f}",
               "messages": info["messages"]}
        if args.topics:
            row.update({k: v for k, v in sorted(info["topics"].items())})
        rows.append(row)
    table = pd.DataFrame(rows).fillna("-")
    print(table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    return 0


def _plot_args(pl: argparse.ArgumentParser) -> None:
    pl.add_argument("paths", nargs="+", help="MCAP files or folders (sweeps: reward vs swept variable with the "
                                              "paper's values; single runs: profiles)")
    pl.add_argument("--out", default="plots", help="output folder (default ./plots)")
    pl.add_argument("--max-profiles", type=_positive_int("--max-profiles"), default=5,
                    help="at most this many runs in the profile figure (default 5)")


def _plot(args: argparse.Namespace) -> int:
    import warnings
    from pathlib import Path

    from .atomic import check_writable
    from .plots import plot_profiles, plot_sweep
    from .recording import LogError, find_logs, load_runs, read_run

    out = Path(args.out)
    try:  # before reading any log
        check_writable(out, what="--out", folder=True)
    except ValueError as e:
        raise UsageError(str(e)) from None
    written = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:  # an unreadable file is skipped with a warning (printed below); none readable: exit 2
            table = load_runs(find_logs(args.paths))
        except LogError as e:
            raise UsageError(str(e)) from None
        paths = list(table["path"])
        if "sweep.swept" in table.columns and table["sweep.swept"].notna().any():
            written += plot_sweep(table[table["sweep.swept"].notna()], out)
        single = [p for p, s in zip(paths, table.get("sweep.swept", [None] * len(paths))) if not isinstance(s, str)]
        if single:
            written += plot_profiles([read_run(p) for p in single[: args.max_profiles]], out)
    for w in caught:
        if issubclass(w.category, UserWarning):
            _message(f"torchbamdp: warning: {w.message}")
    for p in written:
        print(p)
    return 0


def _recover_args(rc: argparse.ArgumentParser) -> None:
    rc.add_argument("file", help="the MCAP file")
    rc.add_argument("--out", default=None, help="output file (default <name>.recovered.mcap)")
    rc.add_argument("--force", action="store_true", help="replace an existing output file")


def _recover(args: argparse.Namespace) -> int:
    from .recording import LogError, read_run, recover

    try:
        before = read_run(args.file)
        dst = recover(args.file, args.out, force=args.force)
    except LogError as e:
        raise UsageError(str(e)) from None
    kept = f"{len(before.tuning)} /tuning messages" if before.tuning and not before.steps else \
        f"{before.steps} complete steps"
    print(f"{dst}: {kept} kept ({'was complete' if before.complete else 'source was unfinished'})")
    return 0


# ----- tune, fit-noise (handlers in torchbamdp/tuning/commands.py) ----------------------------------------


def _add_rollout_gains_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rollout-gains", default=None, metavar="GAINS.json",
                   help="tuned roll-out policy (torchbamdp tune --out): MCTS values its leaves with it, "
                        "--planner rollout runs it alone; recorded in the logs' config")


def _add_planner_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--planner-option", action="append", default=None, metavar="NAME=VALUE",
                   help="set a field of the planner's config (DPWConfig for mcts, MPCConfig for mpc, "
                        "PathwiseMPCConfig for pathwise-mpc), e.g. "
                        "reward_at=sample, learn_in_search=false, exploration=30, rollout_kd=2; repeatable; "
                        "recorded in the logs' planner config")
    p.add_argument("--planner-config", default=None, metavar="FILE.toml",
                   help="the same as NAME = VALUE lines of a TOML file (--planner-option wins)")


def _planner_options(args: argparse.Namespace, planners) -> dict:
    """{planner: {field: value}} from --planner-config and --planner-option for the planners named; each
    option goes to the planner whose config has the field; errors name the option (exit 2)."""
    from .planners.options import config_fields, load_planner_config, parse_planner_options, planner_changes

    raw: dict = {}
    if getattr(args, "planner_config", None):
        try:
            raw.update(load_planner_config(args.planner_config))
        except ValueError as e:
            raise UsageError(f"--planner-config {e}") from None
    try:
        raw.update(parse_planner_options(getattr(args, "planner_option", None)))
    except ValueError as e:
        raise UsageError(f"--planner-option: {e}") from None
    if not raw:
        return {}
    planners = list(dict.fromkeys(planners))
    grouped: dict = {}  # planner -> {field: raw value}, each field to every planner whose config has it
    for name, value in raw.items():
        owners = [pl for pl in planners if name in config_fields(pl)]
        if not owners:
            why = f"no planner of this run ({', '.join(planners)}) takes it"
            if len(planners) == 1:  # the planner's own message: unknown field, or no settable options
                try:
                    planner_changes(planners[0], {name: value})
                except ValueError as e:
                    why = str(e)
            raise UsageError(f"--planner-option {name}={value}: {why}")
        for pl in owners:
            grouped.setdefault(pl, {})[name] = value
    out: dict = {}
    for pl, fields in grouped.items():  # converted and checked together (one field may bound another)
        try:
            out[pl] = planner_changes(pl, fields)
        except ValueError as e:
            raise UsageError(f"--planner-option {e}") from None
    return out


def _rollout_gains(args: argparse.Namespace, model):
    """(policy or None, extra config for the logs) for --rollout-gains."""
    if getattr(args, "rollout_gains", None) is None:
        return None, None
    from .tuning.policies import load_policy

    try:
        pol = load_policy(args.rollout_gains, model)
    except ValueError as e:
        raise UsageError(f"--rollout-gains: {e}") from None
    return pol, {"rollout_gains": {"path": str(args.rollout_gains), **pol.config_dict()}}


def _tune_args(t: argparse.ArgumentParser) -> None:
    _add_scenario_options(t)
    t.add_argument("--policy", choices=("position", "belief-feedback"), default="position",
                   help="position: the paper's roll-out controller (gains kp, kd > 0); belief-feedback: linear "
                        "in the belief-mean error and the parameter stds (default position)")
    t.add_argument("--from-logs", default=None, metavar="DIR",
                   help="start beliefs: every belief logged under DIR (default: the scenario's prior)")
    t.add_argument("--mode", choices=("belief", "closed_loop"), default="belief",
                   help="belief: through the belief MDP G, as the tree's roll-outs; closed_loop: true system and "
                        "filter in the loop (default belief)")
    t.add_argument("--steps", type=_positive_int("--steps"), default=200, help="optimiser steps (default 200)")
    t.add_argument("--batch", type=_positive_int("--batch"), default=256, help="beliefs per step (default 256)")
    t.add_argument("--horizon", type=_positive_int("--horizon"), default=20,
                   help="roll-out steps (default 20, the planner's depth)")
    t.add_argument("--discount", type=_number("--discount", float, 1e-9, "a number in (0, 1]", 1.0), default=0.99,
                   help="discount (default 0.99, the planner's)")
    t.add_argument("--lr", type=_number("--lr", float, 1e-12, "a positive number", 1e6), default=0.05,
                   help="learning rate (default 0.05; Adam on log-gains for position)")
    t.add_argument("--optimizer", choices=("adam", "sgd", "lbfgs"), default="adam", help="(default adam)")
    t.add_argument("--init-kd", type=_nonneg_float("--init-kd"), default=None,
                   help="starting velocity gain (default 0.5 for position, whose gains stay positive and cannot "
                        "leave 0; 0 for belief-feedback)")
    t.add_argument("--seed", type=_seed(), default=0, help="seed of the tuning draws (default 0); evaluate "
                                                            "with other seeds")
    t.add_argument("--out", required=True, metavar="GAINS.json", help="where to write the tuned gains")
    t.add_argument("--runs-out", default=None, help="folder for the /tuning MCAP log (default "
                                                     "$TORCHBAMDP_RUNS_DIR or ./runs)")
    t.add_argument("--no-record", action="store_true", help="do not write the /tuning MCAP log")
    t.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    t.add_argument("--json", action="store_true", help="print one JSON object")


def _fit_noise_args(f: argparse.ArgumentParser) -> None:
    f.add_argument("logs", nargs="+", help="MCAP files or folders of closed-loop runs of one model")
    f.add_argument("--params", nargs="+", default=["process_noise_std"],
                   choices=("process_noise_std", "measurement_noise_std", "param_drift_std"),
                   help="noise fields to fit (default process_noise_std)")
    f.add_argument("--skip-steps", type=_number("--skip-steps", int, 0, "an integer >= 0"), default=0,
                   help="leave the first steps' innovations out (still filtered; default 0)")
    f.add_argument("--json", action="store_true", help='one JSON object: {"process_noise_std": value, ..., '
                                                       '"stderr": {...}, "at_floor": {...}}')


# ----- the table of subcommands -----------------------------------------------------------------------------

Handler = Callable[[argparse.Namespace], int]

#: name -> (one-line help, function adding the options, handler or "package.module:function")
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Handler | str]] = {
    "demo": ("MCTS-DPW against MPC on paired 1D trials with an unknown mass: logged, compared, plotted (<1 min)",
             _demo_args, _demo),
    "run": ("one closed-loop experiment (Algorithm 1) with a planner", _run_args, _run),
    "sweep": ("a named or user-defined sweep, all planners on the same seeds", _sweep_args, _sweep),
    "inspect": ("one row per trial log: status, steps, reward, model, planner, seed", _inspect_args, _inspect),
    "plot": ("the paper's figures from logs alone (PNG and PDF)", _plot_args, _plot),
    "recover": ("rewrite every complete step of an unfinished log into a valid file", _recover_args, _recover),
    "tune": ("tune roll-out gains by gradient through the belief MDP; writes gains.json", _tune_args,
             "torchbamdp.tuning.commands:tune_command"),
    "fit-noise": ("maximum-likelihood noise levels (with standard errors) from logged runs", _fit_noise_args,
                  "torchbamdp.tuning.commands:fit_noise_command"),
    "reproduce": ("the paper's five experiments on paired seeds: CSVs, logs, figures and report.md with paired "
                  "statistics; resumable, local or on Ray", _reproduce_args, _reproduce),
}


def _resolve(handler: Handler | str) -> Handler:
    if callable(handler):
        return handler
    module, _, fn = handler.partition(":")
    return getattr(importlib.import_module(module), fn)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit status 2
        sys.stderr.write(f"torchbamdp: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = _Parser(prog="torchbamdp", description="Simultaneous active parameter estimation and control "
                                               "(Bayes-adaptive MDP, EKF + MCTS-DPW / MPC).")
    p.add_argument("--version", action="version", version=f"torchbamdp {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")
    for name, (help_text, add_args, handler) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        add_args(sp)
        sp.set_defaults(func=handler)
    return p


def _sigterm(signum, frame):  # turn SIGTERM into the same clean stop as Ctrl-C
    raise KeyboardInterrupt


# Long-running commands compile MCTS-DPW's expansion and roll-out steps unless TORCHBAMDP_COMPILE says otherwise:
# a warm start costs 13-30 s once per process and a 1D n = 2000 plan call runs ~7.5-20x faster (docs/benchmarks.md,
# "Planner: plan calls"); the library itself stays eager by default.
COMPILE_BY_DEFAULT = ("run", "sweep", "reproduce")


def main(argv: list[str] | None = None) -> int:
    import signal

    args = build_parser().parse_args(argv)
    if args.command in COMPILE_BY_DEFAULT:
        os.environ.setdefault("TORCHBAMDP_COMPILE", "1")
    signal.signal(signal.SIGTERM, _sigterm)
    debug = bool(os.environ.get("TORCHBAMDP_DEBUG"))
    try:
        return _resolve(args.func)(args)
    except UsageError as e:
        _close_bars()
        sys.stderr.write(f"torchbamdp: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        _close_bars()
        sys.stderr.write("torchbamdp: interrupted (every completed step is kept in the logs)\n")
        return 130
    except OSError as e:  # an output the package writes (atomic.OutputError names the path), a full disk
        if isinstance(e, BrokenPipeError):  # `torchbamdp inspect ... | head`: the reader left; stop quietly
            try:
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, sys.stdout.fileno())
            except OSError:  # pragma: no cover
                pass
            return 141
        _close_bars()
        if debug:
            raise
        where = f" ({e.filename})" if getattr(e, "filename", None) and str(e.filename) not in str(e) else ""
        sys.stderr.write(f"torchbamdp: error: {e}{where}\n")
        return 2
    except ValueError as e:  # bad values that only the library could check (a scenario field, a sweep file)
        _close_bars()
        if debug:
            raise
        sys.stderr.write(f"torchbamdp: error: {e}\n")
        return 2
    except Exception as e:  # anything else: one line, the traceback on request
        _close_bars()
        if debug:
            raise
        sys.stderr.write(f"torchbamdp: failed: {type(e).__name__}: {e} (set TORCHBAMDP_DEBUG=1 for the traceback)\n")
        return 1
    finally:
        _close_bars()


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
