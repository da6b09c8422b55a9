"""Environment steps per second of ``torchbamdp.envs``: the single ``BeliefEnv`` and ``BeliefVectorEnv`` at
several B (one batched filter call per step for all rows).

    python scripts/bench_env.py [--batches 1 64 1024] [--repeats 7] [--steps 50] [--model double-integrator]

A sample is one episode of ``--steps`` steps after a reset (no autoreset inside it), actions a fixed
in-box value, no recording; env steps per second = B * steps / seconds. One torch thread. Medians over the
repeats, after one warm-up episode (numba's few-row kernels load on the first filter call).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

import torchbamdp as tb
from torchbamdp.envs import BeliefEnv, BeliefVectorEnv


def _episode_s(env, action, steps: int) -> float:
    env.reset(seed=0)
    t = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    return time.perf_counter() - t


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--model", default="double-integrator")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    sc = tb.default_scenario(a.model).replace(steps=a.steps)
    U = sc.make_model().u_dim
    rows = []
    cases = [("BeliefEnv", 1, lambda: BeliefEnv(sc))] + \
        [("BeliefVectorEnv", B, (lambda B=B: BeliefVectorEnv(sc, num_envs=B))) for B in a.batches]
    for name, B, make in cases:
        env = make()
        action = np.full(U, 0.3) if name == "BeliefEnv" else np.full((B, U), 0.3)
        _episode_s(env, action, a.steps)  # warm-up
        ts = [_episode_s(env, action, a.steps) for _ in range(a.repeats)]
        med = statistics.median(ts)
        rows.append((name, B, 1e6 * med / a.steps, B * a.steps / med))
    print(f"model {a.model}, {a.steps} steps per episode, median of {a.repeats}, torch threads 1")
    print(f"{'env':>16} {'B':>6} {'us/step':>10} {'env steps/s':>12}")
    for name, B, us, sps in rows:
        print(f"{name:>16} {B:>6} {us:>10.1f} {sps:>12.0f}")


if __name__ == "__main__":
    main()
