"""EKF belief updates per second, torchbamdp (batched) side by side with filterpy (a loop of filters).

    python scripts/bench_ekf.py [--batches 1 32 1024 16384] [--repeats 15]

One step is predict + update. torchbamdp runs with one thread and input validation off (the planner's
path) and on; filterpy's ExtendedKalmanFilter loops over the same beliefs with the same Jacobians
(computed analytically, as filterpy users write them). Medians over the repeats.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

import torchbamdp as tb
from torchbamdp.filters import EKF, EKFConfig


def _median_time(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def _filterpy_1d(b, u, o, model):
    from filterpy.kalman import ExtendedKalmanFilter
    dt = model.dt
    Q = model.process_noise_cov().numpy()
    R = EKF(model).measurement_cov().numpy()
    H = np.eye(2, 3)
    filters = []
    for i in range(b.batch_size):
        f = ExtendedKalmanFilter(dim_x=3, dim_z=2, dim_u=1)
        f.x = b.mean[i].numpy().copy()
        f.P = b.cov[i].numpy().copy()
        f.Q, f.R = Q, R
        filters.append(f)
    un, on = u.numpy(), o.numpy()

    def step():
        for i, f in enumerate(filters):
            v, p, m = f.x
            fu = un[i, 0]
            a = dt / m
            f.x = np.array([v + a * fu, p + dt * v + a * a * fu, m])
            F = np.array([[1, 0, -dt * fu / m**2], [dt, 1, -2 * dt**2 * fu / m**3], [0, 0, 1]])
            f.P = F @ f.P @ F.T + f.Q
            f.update(on[i], lambda x: H, lambda x: H @ x)
    return step


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 32, 1024, 16384])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), float64")
    print(f"{'model':<20} {'B':>6} {'us/step':>10} {'updates/s':>11} {'checked us':>11} {'filterpy upd/s':>15} "
          f"{'ratio':>7}")
    for name in ("double-integrator", "planar-manipulation"):
        sc = tb.default_scenario(name)
        model = sc.make_model()
        model_noisy = sc.make_model()
        fast = EKF(model, EKFConfig(validate=False))
        checked = EKF(model)
        for B in args.batches:
            gen = torch.Generator().manual_seed(0)
            b = sc.initial_belief(B)
            b = tb.Belief(b.mean, b.cov + 0.01 * torch.eye(model.s_dim, dtype=torch.float64))
            u = 10 * torch.randn(B, model.u_dim, generator=gen, dtype=torch.float64)
            s = sc.sample_true_state(B, generator=gen, model=model)
            o = model.observe(model.dynamics(s, u), u)
            reps = max(3, min(args.repeats, int(args.repeats * 1024 / B) + 3))

            def run_fast():
                pm, pc = fast._predict(b.mean, b.cov, u)
                fast._update(pm, pc, u, o)

            t = _median_time(run_fast, reps)
            tc = _median_time(lambda: checked.step(b, u, o), reps)
            fp = ratio = ""
            if name == "double-integrator":
                nfp = min(B, 1024)
                step = _filterpy_1d(b[:nfp], u[:nfp], o[:nfp], model_noisy)
                tf = _median_time(step, 3) / nfp  # per belief
                fp = f"{1 / tf:.3g}"
                ratio = f"{(B / t) * tf:.1f}x"
            print(f"{name:<20} {B:>6} {t * 1e6:>10.0f} {B / t:>11.3g} {tc * 1e6:>11.0f} {fp:>15} {ratio:>7}")


if __name__ == "__main__":
    main()
