"""The ``torchbamdp`` command line."""

from __future__ import annotations

import argparse
import os
import sys

import torch

__all__ = ["main"]


class _UsageError(Exception):
    pass


def _demo(args: argparse.Namespace) -> int:
    """The scenario's filter tracking the unknown mass of the 1D system under a proportional controller."""
    from .scenarios import default_scenario

    torch.set_num_threads(1)
    sc = default_scenario().replace(process_noise_std=args.process_noise)
    model, truth_model = sc.make_model(), sc.make_model(for_filter=False)
    ekf = sc.make_filter(model)
    gen = torch.Generator().manual_seed(args.seed)
    b = sc.initial_belief(args.trials)
    s = sc.sample_true_state(args.trials, generator=gen, model=model)
    noise = torch.Generator().manual_seed(args.seed + 1)
    print(f"1D double integrator, {args.trials} trials, process noise {args.process_noise}, "
          f"prior mass 5 +- {sc.param_std[0]:.2f}")
    true_m = model.physical_params(s, torch.zeros(args.trials, 3, 3, dtype=s.dtype))[0][:, 0]
    print(f"filter {type(ekf).__name__} on {model.param_names[0]} (param_form {model.param_form!r}); masses "
          f"reported as {model.physical_param_names[0]} (Model.physical_params)")
    print("true masses: " + " ".join(f"{v:.2f}" for v in true_m.tolist()))
    print(f"{'step':>4}  " + "  ".join(f"{'m_hat +- std':>15}" for _ in range(args.trials)))
    for t in range(args.steps + 1):
        if t % max(1, args.steps // 10) == 0:
            pm, ps = model.physical_params(b.mean, b.cov)
            print(f"{t:>4}  " + "  ".join(f"{m:7.3f} +- {sd:5.3f}" for m, sd in zip(pm[:, 0].tolist(),
                                                                                     ps[:, 0].tolist())))
        if t == args.steps:
            break
        u = (-4.0 * b.mean[:, 1:2]).clamp(-300, 300)
        s = truth_model.dynamics(s, u)
        s[:, :2] += sc.process_noise_std * torch.randn(args.trials, 2, generator=noise, dtype=s.dtype)
        b = ekf.step(b, u, truth_model.observe(s, u))
    err = (model.physical_params(b.mean, b.cov)[0][:, 0] - true_m).abs()
    print(f"final |m_hat - m|: mean {err.mean():.4f}, max {err.max():.4f}")
    return 0


def _run(args: argparse.Namespace) -> int:
    """One closed-loop experiment: a table (or JSON) of mean total reward and planning time."""
    import json
    import math
    from pathlib import Path

    from .experiments import make_planner
    from .scenarios import default_scenario
    from .simulation import simulate

    torch.set_num_threads(1)
    sc = default_scenario(args.model).replace(reward=args.reward)
    if args.process_noise is not None:
        sc = sc.replace(process_noise_std=args.process_noise)
    if args.param_std is not None:
        sc = sc.with_mass_std(args.param_std)
    if args.filter is not None:
        sc = sc.replace(filter=args.filter)
    if args.param_form is not None:
        sc = sc.replace(model_options={**dict(sc.model_options), "param_form": args.param_form})
    model = sc.make_model()
    flt = sc.make_filter(model)
    planner = make_planner(args.planner, model, iterations=args.iterations, in_flight=args.in_flight, filter=flt)

    def progress(t: int, rec: dict) -> None:
        if not args.json:
            done = int(30 * (t + 1) / args.steps)
            sys.stderr.write(f"\r[{'#' * done}{'.' * (30 - done)}] step {t + 1}/{args.steps} "
                             f"({rec['plan_time_s'] * 1e3:.0f} ms/plan)")
            sys.stderr.flush()

    record: bool | Path = False
    if not args.no_record:
        from .recording.writer import default_runs_dir, run_folder_name

        root = Path(args.out) if args.out else default_runs_dir()
        record = root / run_folder_name(args.model, args.planner, seed=args.seed)
    tr = simulate(sc, planner, trials=args.trials, steps=args.steps, seed=args.seed, planner_name=args.planner, filter=flt,
                  generator=torch.Generator().manual_seed(args.seed), on_step=progress, record=record)
    if not args.json:
        sys.stderr.write("\n")
    files = [str(p) for p in tr.log_paths]
    summary = {"mean_total_reward": tr.mean_total_reward,
               "sem": None if math.isnan(tr.sem_total_reward) else tr.sem_total_reward,
               "ms_per_step": tr.ms_per_step}
    if args.json:
        print(json.dumps({"config": tr.config, "total_rewards": tr.total_reward.tolist(), "summary": summary,
                          "files": files}))
    else:
        sem = "nan" if summary["sem"] is None else f"{summary['sem']:.1f}"
        print(f"{'model':<20} {'planner':<8} {'trials':>6} {'mean total reward':>18} {'sem':>9} {'ms/step':>9}")
        print(f"{args.model:<20} {args.planner:<8} {args.trials:>6} {tr.mean_total_reward:>18.1f} {sem:>9} "
              f"{tr.ms_per_step:>9.2f}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .experiments import load_sweep, run_sweep

    torch.set_num_threads(1)
    try:
        sw = load_sweep(args.sweep)
    except ValueError as e:
        raise _UsageError(str(e)) from None
    rows = run_sweep(sw, trials=args.trials, steps=args.steps, seed=args.seed,
                     out=Path(args.out) if args.out else None, in_flight=args.in_flight,
                     record=not args.no_record, progress=lambda msg: sys.stderr.write(msg + "\n"),
                     filter=args.filter, param_form=args.param_form)
    print(f"{'swept':<18} {'x':>10} {'planner':<14} {'mean total reward':>18} {'sem':>9} {'ms/step':>9}")
    for r in rows:
        print(f"{r['swept']:<18} {r['x']:>10.4g} {r['planner']:<14} {r['mean_total_reward']:>18.1f} "
              f"{r['sem']:>9.1f} {r['ms_per_step']:>9.2f}")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    import json

    from .recording import LogError, find_logs, inspect_log

    try:
        infos = [inspect_log(p) for p in find_logs(args.paths)]
    except LogError as e:
        raise _UsageError(str(e)) from None
    if args.json:
        print(json.dumps(infos, allow_nan=False, default=str))
        return 0
    for info in infos:
        out = info["outcome"]
        sc = info["config"].get("scenario", {})
        print(f"{info['path']}")
        print(f"  status {out.get('status')}, steps {out.get('steps')}, total reward {out.get('total_reward')}, "
              f"duration {info['duration_s']} s, {info['messages']} messages")
        print(f"  model {sc.get('model')}, planner {info['config'].get('planner', {}).get('class')}, "
              f"process noise {sc.get('process_noise_std')}, reward {sc.get('reward')}, "
              f"seed {info['run'].get('seed')}, trial {info['run'].get('trial')}")
        for topic, n in sorted(info["topics"].items()):
            print(f"    {topic:<14} {n:>6}")
    return 0


def _plot(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .plots import plot_profiles, plot_sweep
    from .recording import LogError, find_logs, load_runs, read_run

    try:
        paths = find_logs(args.paths)
        table = load_runs(paths)
    except LogError as e:
        raise _UsageError(str(e)) from None
    out = Path(args.out)
    written = []
    if "sweep.swept" in table.columns and table["sweep.swept"].notna().any():
        written += plot_sweep(table[table["sweep.swept"].notna()], out)
    single = [p for p, s in zip(paths, table.get("sweep.swept", [None] * len(paths))) if not isinstance(s, str)]
    if single:
        written += plot_profiles([read_run(p) for p in single[: args.max_profiles]], out)
    for p in written:
        print(p)
    return 0


def _recover(args: argparse.Namespace) -> int:
    from .recording import LogError, read_run, recover

    try:
        before = read_run(args.file)
        dst = recover(args.file, args.out)
    except LogError as e:
        raise _UsageError(str(e)) from None
    print(f"{dst}: {before.steps} complete steps kept "
          f"({'was complete' if before.complete else 'source was unfinished'})")
    return 0


def _number(name: str, cast, minimum: float, what: str):
    """An argparse type: ``cast(text)``, finite and >= ``minimum``, else a one-line error naming the option."""
    def conv(text: str):
        try:
            v = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} expects {what}, got {text!r}") from None
        if not (v >= minimum) or v == float("inf"):
            raise argparse.ArgumentTypeError(f"{name} expects {what}, got {text}")
        return v
    return conv


def _positive_int(name: str):
    return _number(name, int, 1, "an integer >= 1")


def _nonneg_float(name: str):
    return _number(name, float, 0.0, "a finite number >= 0")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit status 2
        sys.stderr.write(f"torchbamdp: error: {message}\n")
        raise SystemExit(2)


def _filter_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--filter", choices=("ekf", "iekf", "ukf"), default=None,
                   help="filter of every belief update, closed loop and planner (default: the scenario's)")
    p.add_argument("--param-form", choices=("mass", "inverse"), default=None,
                   help="parameter coordinates of the filter: m or 1/m (and J or 1/J) (default: the scenario's)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="torchbamdp", description="Simultaneous active parameter estimation and control "
                                               "(Bayes-adaptive MDP, EKF + MCTS-DPW / MPC).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    d = sub.add_parser("demo", help="the EKF tracking the unknown mass of the 1D system under a P controller")
    d.add_argument("--trials", type=_positive_int("--trials"), default=4, help="trials side by side (default 4)")
    d.add_argument("--steps", type=_positive_int("--steps"), default=50, help="closed-loop steps (default 50)")
    d.add_argument("--process-noise", type=_nonneg_float("--process-noise"), default=0.1,
                   help="process noise sigma on (v, p) (default 0.1)")
    d.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    d.set_defaults(func=_demo)

    r = sub.add_parser("run", help="one closed-loop experiment (Algorithm 1) with a planner")
    r.add_argument("--model", choices=("double-integrator", "planar-manipulation"), default="double-integrator",
                   help="the system (default double-integrator)")
    r.add_argument("--planner", choices=("mcts", "mpc", "rollout"), default="mcts",
                   help="mcts: MCTS-DPW with the paper's preset; mpc: certainty-equivalent MPC; rollout: the "
                        "roll-out position controller alone (default mcts)")
    r.add_argument("--trials", type=_positive_int("--trials"), default=10, help="paired trials (default 10)")
    r.add_argument("--steps", type=_positive_int("--steps"), default=100, help="steps per trial (default 100)")
    r.add_argument("--process-noise", type=_nonneg_float("--process-noise"), default=None,
                   help="process noise sigma (default: the scenario's, 0.1)")
    r.add_argument("--param-std", type=_nonneg_float("--param-std"), default=None,
                   help="initial mass standard deviation sigma_m (default sqrt(10))")
    r.add_argument("--reward", choices=("l1", "l2"), default="l1", help="reward function (default l1)")
    r.add_argument("--iterations", type=_positive_int("--iterations"), default=None,
                   help="MCTS iterations per step (default: Table I, 2000 in 1D, 100 planar)")
    r.add_argument("--in-flight", type=_positive_int("--in-flight"), default=None,
                   help="MCTS simulations per tree batched together (default n // 20; 1 = MCTS.jl's exact "
                        "one-at-a-time semantics, slower)")
    r.add_argument("--seed", type=int, default=0, help="seed of the paired environment noise (default 0)")
    r.add_argument("--out", default=None, help="folder under which the run's MCAP folder is written "
                                                "(default $TORCHBAMDP_RUNS_DIR or ./runs)")
    r.add_argument("--no-record", action="store_true", help="do not write MCAP logs")
    _filter_options(r)
    r.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    r.set_defaults(func=_run)

    w = sub.add_parser("sweep", help="a named or user-defined sweep, all planners on the same seeds")
    w.add_argument("sweep", help="1d-process-noise, 1d-mass-uncertainty, 1d-l1-vs-l2, pm-process-noise, "
                                 "pm-mass-uncertainty, or a JSON file (see torchbamdp.experiments.load_sweep)")
    w.add_argument("--trials", type=_positive_int("--trials"), default=None, help="trials per case (default 30)")
    w.add_argument("--steps", type=_positive_int("--steps"), default=None, help="steps per trial (default 100)")
    w.add_argument("--in-flight", type=_positive_int("--in-flight"), default=None,
                   help="MCTS simulations in flight (default n // 20)")
    w.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    w.add_argument("--out", default=None, help="folder for the result table <sweep>.csv and the sweep's MCAP "
                                                "folder (default: the table is not written, logs go to ./runs)")
    w.add_argument("--no-record", action="store_true", help="do not write MCAP logs")
    _filter_options(w)
    w.set_defaults(func=_sweep)

    i = sub.add_parser("inspect", help="topics, counts, duration, configuration and outcome of MCAP logs")
    i.add_argument("paths", nargs="+", help="MCAP files or folders")
    i.add_argument("--json", action="store_true", help="print JSON instead of the table")
    i.set_defaults(func=_inspect)

    pl = sub.add_parser("plot", help="the paper's figures from logs alone (PNG and PDF)")
    pl.add_argument("paths", nargs="+", help="MCAP files or folders (sweeps: reward vs swept variable with the "
                                              "paper's values; single runs: profiles)")
    pl.add_argument("--out", default="plots", help="output folder (default ./plots)")
    pl.add_argument("--max-profiles", type=_positive_int("--max-profiles"), default=5,
                    help="at most this many runs in the profile figure (default 5)")
    pl.set_defaults(func=_plot)

    rc = sub.add_parser("recover", help="rewrite every complete step of an unfinished log into a valid file")
    rc.add_argument("file", help="the MCAP file")
    rc.add_argument("--out", default=None, help="output file (default <name>.recovered.mcap)")
    rc.set_defaults(func=_recover)
    return p


def _sigterm(signum, frame):  # turn SIGTERM into the same clean stop as Ctrl-C
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import signal

    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _sigterm)
    try:
        return args.func(args)
    except _UsageError as e:
        sys.stderr.write(f"torchbamdp: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("torchbamdp: interrupted (every completed step is kept in the logs)\n")
        return 130
    except ValueError as e:  # bad values that only the library could check (a scenario field, a sweep file)
        if os.environ.get("TORCHBAMDP_DEBUG"):
            raise
        sys.stderr.write(f"torchbamdp: error: {e}\n")
        return 2
    except Exception as e:  # anything else: one line, the traceback on request
        if os.environ.get("TORCHBAMDP_DEBUG"):
            raise
        sys.stderr.write(f"torchbamdp: failed: {type(e).__name__}: {e} (set TORCHBAMDP_DEBUG=1 for the traceback)\n")
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
