"""Does batching W simulations per tree (simulations_in_flight) lose reward? Paired closed-loop comparison.

    python scripts/compare_in_flight.py --iterations 200 --in-flight 1 10 --trials 10 --steps 100 --noise 1.0

Same seed for every W: the same true masses and noise sequences. Prints each W's mean total reward with
its standard error and the paired difference to the first W (mean +- standard error of the differences).
"""

from __future__ import annotations

import argparse
import math

import torch

import torchbamdp as tb
from torchbamdp.planners import DPWConfig, MCTSDPW


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--in-flight", type=int, nargs="+", default=[1, 10])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--noise", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    sc = tb.default_scenario().replace(process_noise_std=args.noise)
    model = sc.make_model()
    totals = {}
    for w in args.in_flight:
        planner = MCTSDPW(model, DPWConfig.paper_1d(n_iterations=args.iterations, simulations_in_flight=w))
        tr = tb.simulate(sc, planner, trials=args.trials, steps=args.steps, record=False,
                         generator=torch.Generator().manual_seed(args.seed))
        totals[w] = tr.total_reward
        print(f"n={args.iterations} W={w:>4}: {tr.mean_total_reward:10.1f} +- {tr.sem_total_reward:7.1f}  "
              f"({tr.ms_per_step:.1f} ms per tree-step)", flush=True)
    ref = args.in_flight[0]
    for w in args.in_flight[1:]:
        d = totals[w] - totals[ref]
        print(f"paired difference W={w} - W={ref}: {float(d.mean()):+.1f} +- {float(d.std() / math.sqrt(d.numel())):.1f}")


if __name__ == "__main__":
    main()
