"""PathwiseMPC: planning time per tree-step and a paired closed loop against the CE-MPC baseline.

    python scripts/bench_pathwise_mpc.py --speed                     # ms per tree-step, 1D, B = 30 (one thread)
    python scripts/bench_pathwise_mpc.py --speed --set optimizer_steps=5 --set futures=8
    python scripts/bench_pathwise_mpc.py --closed-loop --trials 30 --steps 100

``--speed``: the wall time of ``PathwiseMPC.plan`` on the prior of the 1D default scenario with process noise
sigma 1 (B rows), after one warm-up call, median over ``--reps`` calls (each a new generator seed, warm starts
kept as in a run), divided by B; also the process's CPU time, the better measure on a shared machine.
``--closed-loop``: ``simulate(default_scenario().replace(process_noise_std=1.0), planner, trials, steps,
generator=Generator().manual_seed(100), record=False)`` for ``make_planner("pathwise-mpc")`` and
``make_planner("mpc")``, and ``analysis.paired_difference`` of the total rewards (pathwise minus MPC).
``--set NAME=VALUE`` changes a :class:`~torchbamdp.planners.PathwiseMPCConfig` field (both modes).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

import torchbamdp as tb  # noqa: E402
from torchbamdp.analysis import paired_difference  # noqa: E402
from torchbamdp.experiments import make_planner  # noqa: E402
from torchbamdp.planners.options import parse_planner_options, planner_changes  # noqa: E402


def _revision() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def speed(changes: dict, B: int, reps: int) -> dict:
    sc = tb.default_scenario().replace(process_noise_std=1.0)
    model = sc.make_model()
    planner = make_planner("pathwise-mpc", model, filter=sc.make_filter(model), **changes)
    belief = sc.initial_belief(B)
    planner.plan(belief, generator=torch.Generator().manual_seed(0))
    times, cpu = [], []
    for k in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        planner.plan(belief, generator=torch.Generator().manual_seed(k + 1))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    c = planner.config
    return {"revision": _revision(), "B": B, "horizon": c.horizon, "futures": c.futures,
            "optimizer_steps": c.optimizer_steps, "parametrization": c.parametrization, "reps": reps,
            "ms_per_tree_step": 1e3 * statistics.median(times) / B,
            "ms_per_tree_step_min": 1e3 * min(times) / B, "cpu_ms_per_tree_step": 1e3 * statistics.median(cpu) / B,
            "load_average": os.getloadavg()[0]}


def closed_loop(changes: dict, trials: int, steps: int) -> dict:
    sc = tb.default_scenario().replace(process_noise_std=1.0)
    model = sc.make_model()
    totals, ms = {}, {}
    for name in ("pathwise-mpc", "mpc"):
        kw = dict(filter=sc.make_filter(model), **changes) if name == "pathwise-mpc" else {}
        planner = make_planner(name, model, **kw)
        tr = tb.simulate(sc, planner, trials=trials, steps=steps, generator=torch.Generator().manual_seed(100),
                         record=False)
        totals[name], ms[name] = tr.total_reward, tr.ms_per_step
        print(f"{name}: mean total {float(tr.total_reward.mean()):.1f}, {tr.ms_per_step:.1f} ms/trial-step",
              file=sys.stderr, flush=True)
    st = paired_difference(totals["pathwise-mpc"], totals["mpc"])
    return {"revision": _revision(), "trials": trials, "steps": steps, "changes": changes,
            "pathwise_mean": float(totals["pathwise-mpc"].mean()), "mpc_mean": float(totals["mpc"].mean()),
            "diff": st.diff, "se": st.se, "p_value": st.p_value, "ms_per_step": ms}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", action="store_true")
    ap.add_argument("--closed-loop", action="store_true")
    ap.add_argument("--set", action="append", default=None, metavar="NAME=VALUE")
    ap.add_argument("--B", type=int, default=30)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    changes = planner_changes("pathwise-mpc", parse_planner_options(args.set))
    if args.speed:
        print(json.dumps(speed(changes, args.B, args.reps)), flush=True)
    if args.closed_loop:
        print(json.dumps(closed_loop(changes, args.trials, args.steps)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
