"""Consistency table of the filters: {EKF, IEKF, UKF} x {mass, inverse} x {1D, planar} x {R = 0, R std 0.01}.

    python scripts/consistency.py [--trials-1d 20000] [--trials-planar 5000] [--steps-1d 100]
                                  [--steps-planar 50] [--out consistency.csv] [--only 1d|planar]
                                  [--r-std 0 0.01] [--forms mass inverse] [--filters ekf iekf ukf]

Closed loop under the paper's roll-out position controller, true parameters drawn from the prior
(torchbamdp.filters.consistency). Prints one markdown row per configuration: mean parameter NEES (dof P) at
t = 1, 10, 50 (100), the share of rows outside the 95% chi-square interval at t = 10, the share of
parameter errors beyond 3 std at t = 1, 10, 100 (50), the mean NIS (dof Z), invalid updates and NIS flags
(chi-square 99.9%) over all updates, and the mean-NEES 95% bound for reference.
"""

from __future__ import annotations

import argparse
import time

import torch

import torchbamdp as tb
from torchbamdp.filters import consistency


def _g(v: float) -> str:
    return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.1e}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials-1d", type=int, default=20000)
    ap.add_argument("--trials-planar", type=int, default=5000)
    ap.add_argument("--steps-1d", type=int, default=100)
    ap.add_argument("--steps-planar", type=int, default=50)
    ap.add_argument("--filters", nargs="+", default=["ekf", "iekf", "ukf"])
    ap.add_argument("--only", choices=("1d", "planar"), default=None)
    ap.add_argument("--r-std", type=float, nargs="+", default=[0.0, 0.01], help="measurement noise stds")
    ap.add_argument("--forms", nargs="+", default=["mass", "inverse"])
    ap.add_argument("--out", default=None, help="CSV of every per-step row")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    models = [("1d", "double-integrator", args.trials_1d, args.steps_1d),
              ("planar", "planar-manipulation", args.trials_planar, args.steps_planar)]
    frames = []
    print("| model | R std | form | filter | NEES t=1 | t=10 | t=50 | t=end | out95 t=10 | >3sd t=1 | t=10 | t=end "
          "| NIS mean (dof) | invalid | NIS>99.9% | updates | bound (mean NEES 95%) | s |")
    print("|" + "---|" * 18)
    for key, name, trials, steps in models:
        if args.only and args.only != key:
            continue
        for r in args.r_std:
            for form in args.forms:
                sc = tb.default_scenario(name).replace(model_options={"param_form": form}, measurement_noise_std=r)
                for f in args.filters:
                    t0 = time.perf_counter()
                    df = consistency(sc, f, trials=trials, steps=steps, seed=args.seed)
                    wall = time.perf_counter() - t0
                    at = lambda t, c: df[c].iloc[t - 1]  # noqa: E731
                    print(f"| {key} | {r:g} | {form} | {f} | {_g(at(1, 'nees_mean'))} | {_g(at(10, 'nees_mean'))} | "
                          f"{_g(at(min(50, steps), 'nees_mean'))} | {_g(at(steps, 'nees_mean'))} | "
                          f"{at(10, 'nees_out'):.3f} | {at(1, 'err3'):.4f} | {at(10, 'err3'):.4f} | "
                          f"{at(steps, 'err3'):.4f} | {_g(df.nis_mean.mean())} ({df.attrs['nis_dof']}) | "
                          f"{int(df.invalid.sum())} | {int(df.nis_flag.sum())} | {trials * steps} | "
                          f"[{df.nees_lo.iloc[0]:.3f}, {df.nees_hi.iloc[0]:.3f}] | {wall:.0f} |", flush=True)
                    frames.append(df.assign(model=key, r_std=r, form=form, filter=f))
    if args.out:
        import pandas as pd

        pd.concat(frames).to_csv(args.out, index=False)


if __name__ == "__main__":
    main()
