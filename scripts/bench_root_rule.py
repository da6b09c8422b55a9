"""What the root's options cost per tree-step: one plan call of B trees for the default search and each root
option, side by side in one run (interleaved rounds, medians), eager, 1D.

    python scripts/bench_root_rule.py --B 30 --n 500 --rounds 5

Variants: ``default`` (``make_planner("mcts")``: the paper's preset, W = 20), ``pg`` (policy-centred proposals),
``pg-keep`` (+ ``root_action="prior_unless_better"``), ``pg-crn-keep`` (+ ``root_crn``), ``pg-sh-keep``
(+ ``root_search="sequential_halving"``), ``qnorm`` (``q_normalization="min_max"``, c = 1). Prints ms per
tree-step (median over rounds of one call / B) and the ratio to ``default``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import torchbamdp as tb
from torchbamdp.experiments import make_planner

VARIANTS = {
    "default": {},
    "pg": {"action_proposal": "policy_gaussian"},
    "pg-keep": {"action_proposal": "policy_gaussian", "root_action": "prior_unless_better"},
    "pg-crn-keep": {"action_proposal": "policy_gaussian", "root_action": "prior_unless_better", "root_crn": True},
    "pg-sh-keep": {"action_proposal": "policy_gaussian", "root_action": "prior_unless_better", "root_crn": True,
                   "root_search": "sequential_halving"},
    "qnorm": {"q_normalization": "min_max", "exploration": 1.0},
}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--B", type=int, default=30)
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    sc = tb.default_scenario()
    model = sc.make_model()
    b = sc.initial_belief(a.B)
    planners = {v: make_planner("mcts", model, iterations=a.n, **kw) for v, kw in VARIANTS.items()}
    for p in planners.values():  # warm-up: numba kernels, working trees
        p.plan(b, generator=torch.Generator().manual_seed(0))
    times = {v: [] for v in planners}
    for r in range(a.rounds):
        order = list(planners) if r % 2 == 0 else list(reversed(planners))
        for v in order:
            t0 = time.perf_counter()
            planners[v].plan(b, generator=torch.Generator().manual_seed(r + 1))
            times[v].append((time.perf_counter() - t0) * 1e3 / a.B)
    base = statistics.median(times["default"])
    print(f"1D, B = {a.B}, n = {a.n}, W = 20, eager, {a.rounds} interleaved rounds (ms per tree-step, median)")
    for v, ts in times.items():
        m = statistics.median(ts)
        print(f"  {v:>12}: {m:7.2f} ms  ({m / base:.2f}x default)")


if __name__ == "__main__":
    main()
