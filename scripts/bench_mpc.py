"""Benchmark the certainty-equivalent MPC: solves per second per belief (horizon 20).

Run:  python scripts/bench_mpc.py [--solves 200]

For each case, ``--solves`` single-row beliefs (the scenario's initial belief with the position and the
first parameter perturbed by a fixed-seed RNG) are planned one at a time with ``MPC.plan``; the table gives
medians per solve of: the whole ``plan`` call (linearisation by autograd + parameter update + cvxpy solve),
the cvxpy ``problem.solve`` call, and the solver's own time (``problem.solver_stats.solve_time``), so that
the difference shows cvxpy's per-solve overhead. The last line plans all beliefs in one batched call.
Target: >= 250 plans/s for the 1D L1 problem.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

import torchbamdp
from torchbamdp import Belief
from torchbamdp.models import DoubleIntegrator1D, PlanarManipulation
from torchbamdp.planners.mpc import MPC, MPCConfig

CASES = [
    ("1D L1", "double-integrator", lambda: DoubleIntegrator1D(reward="l1"), MPCConfig()),
    ("1D L1 LP (no tie-breaker)", "double-integrator", lambda: DoubleIntegrator1D(reward="l1"),
     MPCConfig(tie_breaker=0.0)),
    ("1D L1 HiGHS QP", "double-integrator", lambda: DoubleIntegrator1D(reward="l1"), MPCConfig(solver="HIGHS")),
    ("1D L2", "double-integrator", lambda: DoubleIntegrator1D(reward="l2"), MPCConfig()),
    ("planar L1", "planar-manipulation", lambda: PlanarManipulation(reward="l1"), MPCConfig()),
    ("planar L1 LP (no tie-breaker)", "planar-manipulation", lambda: PlanarManipulation(reward="l1"),
     MPCConfig(tie_breaker=0.0)),
]


def beliefs(scenario: str, n: int, seed: int = 0) -> list[Belief]:
    b0 = torchbamdp.default_scenario(scenario).initial_belief(1)
    model_x = 2 if scenario == "double-integrator" else 6
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        mean = b0.mean.clone()
        pos = 1 if scenario == "double-integrator" else 0
        mean[0, pos] += float(rng.normal(0.0, 3.0))
        mean[0, model_x] = max(1.0, float(mean[0, model_x]) + float(rng.normal(0.0, 1.0)))
        out.append(Belief(mean, b0.cov.clone()))
    return out


def bench(model_fn, config: MPCConfig, scenario: str, n: int) -> dict:
    torch.set_num_threads(1)
    mpc = MPC(model_fn(), config)
    bs = beliefs(scenario, n)
    mpc.plan(bs[0])  # build + compile (not timed)
    plan_t, solve_t, solver_t, fallbacks = [], [], [], 0
    for b in bs:
        t0 = time.perf_counter()
        r = mpc.plan(b)
        plan_t.append(time.perf_counter() - t0)
        solve_t.append(float(r.info["solve_time_s"][0]))
        st = mpc._problem.solver_stats
        solver_t.append(float(st.solve_time) if st is not None and st.solve_time is not None else float("nan"))
        fallbacks += int(r.info["fallback"][0])
    med = statistics.median
    return {"solver": mpc.solver, "plan_ms": 1e3 * med(plan_t), "solve_ms": 1e3 * med(solve_t),
            "solver_ms": 1e3 * med(solver_t), "per_s": 1.0 / med(plan_t), "fallbacks": fallbacks}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solves", type=int, default=200)
    args = ap.parse_args()
    print(f"# python scripts/bench_mpc.py --solves {args.solves}   (horizon 20, one belief per plan call, "
          f"torch threads 1)")
    hdr = f"| {'case':<30} | {'solver':<8} | {'plan ms':>7} | {'cvxpy solve ms':>14} | {'solver ms':>9} | " \
          f"{'plans/s':>7} | {'fallbacks':>9} |"
    print(hdr)
    print("|" + "|".join("-" * (len(c)) for c in hdr.split("|")[1:-1]) + "|")
    for name, scenario, model_fn, config in CASES:
        r = bench(model_fn, config, scenario, args.solves)
        print(f"| {name:<30} | {r['solver']:<8} | {r['plan_ms']:7.2f} | {r['solve_ms']:14.2f} | "
              f"{r['solver_ms']:9.2f} | {r['per_s']:7.0f} | {r['fallbacks']:9d} |")
    # one batched call: the linearisation is shared by the rows, the solves stay sequential
    mpc = MPC(DoubleIntegrator1D(reward="l1"))
    bs = beliefs("double-integrator", args.solves)
    batch = Belief(torch.cat([b.mean for b in bs]), torch.cat([b.cov for b in bs]))
    mpc.plan(batch[0])
    t0 = time.perf_counter()
    r = mpc.plan(batch)
    per = (time.perf_counter() - t0) / args.solves
    print(f"| {'1D L1, one batch of ' + str(args.solves):<30} | {mpc.solver:<8} | {1e3 * per:7.2f} | "
          f"{1e3 * float(r.info['solve_time_s'].median()):14.2f} | {'':>9} | {1.0 / per:7.0f} | "
          f"{int(r.info['fallback'].sum()):9d} |")
    print("plan ms: mean per row for the batch line, median otherwise.")


if __name__ == "__main__":
    main()
