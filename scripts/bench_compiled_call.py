"""Median wall time of one compiled expansion + roll-out call (``CompiledRollout.expand_rollout``) at R rows.

The call a wave of MCTS-DPW makes with ``TORCHBAMDP_COMPILE=1`` on the 1D preset: G for R new children and the
position controller's roll-out of ``--steps`` steps from each, in one compiled call (R = B x W: 20 is a B = 1
wave, 600 a B = 30 wave at W = 20). For side-by-side comparisons of two revisions (alternate processes):

    for r in 1 2; do for T in /work/wt/old /work/main; do for R in 20 600; do
        (cd $T && PYTHONPATH=$T python scripts/bench_compiled_call.py --rows $R --label $T); done; done; done

The first call of a process compiles (or loads from inductor's cache); ``ret`` (the sum of the returns) shows
whether two revisions computed alike.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=600, help="R, the rows of the call")
    ap.add_argument("--steps", type=int, default=19, help="roll-out steps per row")
    ap.add_argument("--reps", type=int, default=200, help="timed calls")
    ap.add_argument("--label", default="")
    a = ap.parse_args(argv)
    os.environ["TORCHBAMDP_COMPILE"] = "1"
    import torch
    import torchbamdp
    from torchbamdp.planners import DPWConfig, MCTSDPW
    from torchbamdp.runtime import malloc_library

    sc = torchbamdp.default_scenario("double-integrator")
    planner = MCTSDPW(sc.make_model(), DPWConfig.paper_1d(n_iterations=200, simulations_in_flight=20))
    planner.__dict__["_plan_memo"] = {}  # what plan() sets up for the call's memo (MCTSDPW._per_call)
    comp = planner._compiled_rollout()
    if comp is None or not comp.fused_expansion:
        raise SystemExit("the compiled expansion + roll-out call does not apply here (no compiler?)")
    g = torch.Generator().manual_seed(1)
    b = sc.initial_belief(a.rows)
    u = (torch.rand(a.rows, 1, generator=g, dtype=b.mean.dtype) * 2 - 1) * 100
    keys = torch.randint(0, 2 ** 62, (a.rows,), generator=g)
    steps = torch.full((a.rows,), a.steps, dtype=torch.int64)
    ts = []
    with torch.no_grad():
        for k in range(a.reps + 5):
            t = time.perf_counter()
            out = comp.expand_rollout(b.mean, b.cov, u, keys, (7, k % 50), steps, (8, k % 50))
            ts.append(time.perf_counter() - t)
    print(json.dumps(dict(label=a.label, rows=a.rows, steps=a.steps, reps=a.reps, malloc=malloc_library(),
                          threads=torch.get_num_threads(), us=round(1e6 * statistics.median(ts[5:]), 1),
                          ret=float(out[4].sum()))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
