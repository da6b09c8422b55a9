"""Handlers of ``torchbamdp tune`` and ``torchbamdp fit-noise`` (the options are declared in ``cli.py``)."""

from __future__ import annotations

import argparse
import json
import math
import sys

__all__ = ["tune_command", "fit_noise_command"]


def tune_command(args: argparse.Namespace) -> int:
    """Tune a roll-out policy and write its gains.json."""
    import torch

    from ..atomic import check_writable
    from ..cli import UsageError, _scenario_from_args
    from .data import beliefs_from_logs
    from .objective import Objective, ObjectiveConfig
    from .policies import make_policy, save_policy
    from .tune import TuningInterrupted, tune

    torch.set_num_threads(1)
    try:  # before any work: the gains file and the log folder can be written
        check_writable(args.out, what="--out")
        if args.runs_out and not args.no_record:
            check_writable(args.runs_out, what="--runs-out", folder=True)
    except ValueError as e:
        raise UsageError(str(e)) from None
    sc = _scenario_from_args(args)
    obj = Objective.for_scenario(sc, ObjectiveConfig(mode=args.mode, horizon=args.horizon, discount=args.discount))
    pool = None
    if args.from_logs:
        from ..recording import LogError

        try:
            pool = beliefs_from_logs(args.from_logs)
        except (LogError, ValueError) as e:
            raise UsageError(f"--from-logs {args.from_logs}: {e}") from None
        if pool.dim != obj.model.s_dim:
            raise UsageError(f"--from-logs {args.from_logs}: beliefs of dimension {pool.dim}, the model "
                             f"{args.model} has {obj.model.s_dim}")
    kd = args.init_kd if args.init_kd is not None else (0.5 if args.policy == "position" else 0.0)
    policy = make_policy(args.policy, obj.model, kd=kd)
    log = True if not args.no_record else False
    if log and args.runs_out:
        from ..recording.writer import run_folder_name
        from pathlib import Path

        log = Path(args.runs_out) / run_folder_name(f"tuning-{args.model}", args.policy, seed=args.seed) / "tuning.mcap"
    def save(res):
        return save_policy(res.policy, args.out, extra={
            "tuned": {"mode": args.mode, "horizon": args.horizon, "discount": args.discount, "steps": args.steps,
                      "batch": args.batch, "lr": args.lr, "seed": args.seed, "from_logs": args.from_logs,
                      "scenario": sc.to_dict(), "best_step": res.best_step, "best_return": res.best_return,
                      "initial_return": res.initial_return, "log": str(res.log_path) if res.log_path else None,
                      "status": "interrupted" if res.interrupted else "complete",
                      "interrupted": res.interrupted, "steps_done": len(res.history)}})

    try:
        res = tune(policy, obj, steps=args.steps, lr=args.lr, batch=args.batch, seed=args.seed, beliefs=pool,
                   optimizer=args.optimizer, log=log, progress=not args.no_progress)
    except TuningInterrupted as e:  # keep the best validated gains so far, marked interrupted
        path = save(e.result)
        sys.stderr.write(f"torchbamdp: tuning interrupted after {len(e.result.history)} of {args.steps} steps; "
                         f"the best validated gains so far (step {e.result.best_step}) are in {path} "
                         f"(marked interrupted)\n")
        raise
    path = save(res)
    if args.json:
        print(json.dumps({"gains": res.params, "best_return": res.best_return, "initial_return": res.initial_return,
                          "best_step": res.best_step, "out": str(path),
                          "log": str(res.log_path) if res.log_path else None}, allow_nan=False))
        return 0
    print(f"policy {type(res.policy).__name__} ({args.mode}, horizon {args.horizon}, {args.steps} steps x "
          f"{args.batch} beliefs)")
    print(f"validation return: start {res.initial_return:.1f} -> best {res.best_return:.1f} (step {res.best_step})")
    import numpy as np

    for k, v in res.params.items():
        a = np.asarray(v)
        print(f"  {k} = {json.dumps(v)}" if a.size <= 8 else f"  {k}: {' x '.join(map(str, a.shape))} array, "
              f"|max| {np.abs(a).max():.3g} (see {args.out})")
    print(f"gains: {path}")
    if res.log_path:
        print(f"log: {res.log_path}")
    return 0


def fit_noise_command(args: argparse.Namespace) -> int:
    """Fit noise levels to logged runs."""
    import torch

    from ..cli import UsageError
    from ..recording import LogError
    from .noise import fit_noise

    torch.set_num_threads(1)
    try:
        fit = fit_noise(args.logs, params=tuple(args.params), skip_steps=args.skip_steps)
    except LogError as e:
        raise UsageError(str(e)) from None
    except ValueError as e:  # the library names its argument; the command line names the option
        msg = str(e)
        raise UsageError("--skip-steps " + msg.removeprefix("skip_steps: ") if msg.startswith("skip_steps:")
                         else msg) from None
    d = fit.to_dict()
    if args.json:
        print(json.dumps(d, allow_nan=False))
        return 0
    print(f"{'field':<24} {'value':>12} {'stderr':>12}  note")
    for k in args.params:
        se = d["stderr"][k]
        note = "at the filter's R floor: not identifiable (no measurement noise detected)" if d["at_floor"][k] else ""
        v = "-" if d[k] is None else format(d[k], ".5g")  # None: not finite (the warning below)
        print(f"{k:<24} {v:>12} {'-' if se is None else format(se, '.3g'):>12}  {note}")
    print(f"{fit.innovations} innovations, log-likelihood {fit.log_likelihood:.2f}")
    if any(not math.isfinite(v) for v in fit.values.values()):
        sys.stderr.write("torchbamdp: warning: a fitted value is not finite\n")
    return 0
