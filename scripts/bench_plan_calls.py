"""Median wall and CPU time of repeated MCTS-DPW plan calls in this process, and a fingerprint of the last plan.

For side-by-side comparisons of two revisions on a noisy machine: run it alternately from each tree (interleaved
processes), e.g.

    for r in 1 2; do for T in /work/wt/old /work/main; do
        (cd $T && PYTHONPATH=$T python scripts/bench_plan_calls.py --B 1 --reps 10 --label $T); done; done

Each call of a process plans with seeds 0, 1, ... after two warm-up calls (which compile, or load the compiled
steps from inductor's cache). The fingerprint (sum of the root values and of the actions of the last call) shows
whether two revisions planned alike. ``TORCHBAMDP_COMPILE`` defaults to 1 here (the CLI's default).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=("1d", "planar"), default="1d")
    ap.add_argument("--n", type=int, default=2000, help="simulations per plan call")
    ap.add_argument("--W", type=int, default=20, help="simulations in flight")
    ap.add_argument("--B", type=int, default=1, help="trees (belief rows) per call")
    ap.add_argument("--mode", choices=("belief", "state"), default="belief", help="DPWConfig.rollout_mode")
    ap.add_argument("--reps", type=int, default=10, help="timed calls")
    ap.add_argument("--label", default="")
    a = ap.parse_args(argv)
    os.environ.setdefault("TORCHBAMDP_COMPILE", "1")
    import torch
    import torchbamdp
    from torchbamdp.planners import DPWConfig, MCTSDPW

    name, ctor = {"1d": ("double-integrator", "paper_1d"), "planar": ("planar-manipulation", "paper_planar")}[a.preset]
    sc = torchbamdp.default_scenario(name)
    model = sc.make_model()
    belief = sc.initial_belief(a.B)
    planner = MCTSDPW(model, getattr(DPWConfig, ctor)(n_iterations=a.n, simulations_in_flight=a.W,
                                                      rollout_mode=a.mode))
    for seed in (1001, 1002):
        planner.plan(belief, generator=torch.Generator().manual_seed(seed))
    wall, cpu = [], []
    for k in range(a.reps):
        t, c = time.perf_counter(), time.process_time()
        res = planner.plan(belief, generator=torch.Generator().manual_seed(k))
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    from torchbamdp.runtime import malloc_library
    print(json.dumps(dict(label=a.label, preset=a.preset, n=a.n, W=a.W, B=a.B, mode=a.mode, reps=a.reps,
                          compiled=os.environ["TORCHBAMDP_COMPILE"], malloc=malloc_library(),
                          threads=torch.get_num_threads(),
                          wall_ms=round(1e3 * statistics.median(wall), 1), cpu_ms=round(1e3 * statistics.median(cpu), 1),
                          tree_ms=round(1e3 * statistics.median(wall) / a.B, 2),
                          value_sum=float(res.value.sum()), action_sum=float(res.action.sum()))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
