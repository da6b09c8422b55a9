"""Filter belief updates per second, torchbamdp (batched) side by side with filterpy (a loop of filters).

    python scripts/bench_ekf.py [--batches 1 32 1024 16384] [--repeats 15] [--filters ekf iekf ukf]
    python scripts/bench_ekf.py --jacobian [--batches 1 16384]   # the dynamics Jacobian alone

One step is predict + update. torchbamdp runs with one thread, through the public ``step`` (input checks
on: what the speed targets are about) and through the unchecked internals (the planner's path), for the
EKF, the iterated EKF and the UKF on the 1D model in its default form (1/m) and the mass form, and the
planar model. filterpy loops over the same beliefs: ``ExtendedKalmanFilter`` with the analytic Jacobians
(as filterpy users write them) next to the EKF and IEKF rows (the 1D observation is linear, so the IEKF
is the EKF there), ``UnscentedKalmanFilter`` with the same Merwe sigma points next to the UKF rows.
Medians over the repeats; the ratio is torchbamdp's public step against filterpy in the same run. The
``ekf/ag`` rows run the EKF on the same 1D model without its closed-form dynamics Jacobian
(``Model.dynamics_and_jacobian``), i.e. on autograd's.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

import torchbamdp as tb
from torchbamdp.filters import EKF, make_filter


def _median_time(fn, repeats: int, *, min_sample_s: float = 0.02) -> float:
    """Median seconds per call of fn over ``repeats`` samples; a sample times a block of calls lasting at least
    ``min_sample_s`` (one call for large B, hundreds at B = 1, where a single call is near the timer's noise)."""
    fn()
    t = time.perf_counter()
    fn()
    inner = max(1, int(min_sample_s / max(time.perf_counter() - t, 1e-9)))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        ts.append((time.perf_counter() - t) / inner)
    return statistics.median(ts)


def _filterpy_1d(b, u, o, model):
    from filterpy.kalman import ExtendedKalmanFilter
    dt = model.dt
    inv = model.param_form == "inverse"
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

    def advance(i, f):
        v, p, m = f.x
        fu = un[i, 0]
        a = dt * m if inv else dt / m  # m holds theta = 1/m in the inverse form
        da = dt if inv else -a / m
        f.x = np.array([v + a * fu, p + dt * v + a * a * fu, m])
        F = np.array([[1, 0, fu * da], [dt, 1, 2 * a * fu * da], [0, 0, 1]])
        f.P = F @ f.P @ F.T + f.Q
        f.update(on[i], lambda x: H, lambda x: H @ x)
    return _from_the_same_beliefs(filters, advance)


def _filterpy_ukf_1d(b, u, o, model, cfg):
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
    dt = model.dt
    inv = model.param_form == "inverse"
    Q = model.process_noise_cov().numpy()
    R = EKF(model).measurement_cov().numpy()

    def fx(x, dt_, u=0.0):
        v, p, m = x
        a = dt * m if inv else dt / max(m, 1e-9)
        return np.array([v + a * u, p + dt * v + a * a * u, m])

    def hx(x, u=0.0):
        return x[:2]

    filters = []
    for i in range(b.batch_size):
        pts = MerweScaledSigmaPoints(3, alpha=cfg.alpha, beta=cfg.beta, kappa=cfg.kappa)
        f = UnscentedKalmanFilter(dim_x=3, dim_z=2, dt=dt, hx=hx, fx=fx, points=pts)
        f.x, f.P, f.Q, f.R = b.mean[i].numpy().copy(), b.cov[i].numpy().copy(), Q, R
        filters.append(f)
    un, on = u.numpy(), o.numpy()

    def advance(i, f):
        f.predict(u=un[i, 0])
        f.update(on[i], u=un[i, 0])
    return _from_the_same_beliefs(filters, advance)


def _autograd_variant(model):
    """A copy of the model without its closed-form ``dynamics_and_jacobian``: the filters use autograd."""
    import copy
    variant = copy.deepcopy(model)
    variant.__class__ = type(f"Autograd{type(model).__name__}", (type(model),),
                             {"dynamics_and_jacobian": lambda self, s, u: None})
    return variant


def _from_the_same_beliefs(filters, advance):
    """A step function that resets every filterpy filter to its starting belief and calls advance(i, f):
    every call steps from the same beliefs, as the torchbamdp side does."""
    x0 = [f.x.copy() for f in filters]
    P0 = [f.P.copy() for f in filters]

    def step():
        for i, f in enumerate(filters):
            f.x, f.P = x0[i].copy(), P0[i].copy()
            advance(i, f)
    return step


def _jacobian_rows(batches, repeats) -> None:
    """The dynamics Jacobian alone: autograd (value_and_jacobian) against the model's closed form."""
    from torchbamdp.filters.jacobian import value_and_jacobian
    from torchbamdp.models import DoubleIntegrator1D
    print(f"{'1D model (param_form, b_form)':<32} {'B':>6} {'autograd us':>12} {'closed form us':>15} {'ratio':>6}")
    for pf in ("inverse", "mass"):
        for bf in ("paper", "physical"):
            model = DoubleIntegrator1D(param_form=pf, b_form=bf)
            for B in batches:
                gen = torch.Generator().manual_seed(0)
                s = torch.randn(B, 3, generator=gen, dtype=torch.float64)
                s[:, 2] = 0.5 + 0.1 * torch.rand(B, generator=gen, dtype=torch.float64)
                u = 10 * torch.randn(B, 1, generator=gen, dtype=torch.float64)
                reps = max(5, min(20 * repeats, int(repeats * 16384 / B)))
                ta = _median_time(lambda: value_and_jacobian(model.dynamics, s, u, 3), reps)
                th = _median_time(lambda: model.dynamics_and_jacobian(s, u), reps)
                print(f"{f'({pf}, {bf})':<32} {B:>6} {ta * 1e6:>12.0f} {th * 1e6:>15.0f} {ta / th:>5.1f}x", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 32, 1024, 16384])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--filters", nargs="+", default=["ekf", "iekf", "ukf"])
    ap.add_argument("--filterpy-rows", type=int, default=512, help="beliefs in filterpy's loop (per-belief time)")
    ap.add_argument("--jacobian", action="store_true",
                    help="only the 1D dynamics Jacobian: autograd against the model's closed form")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), float64")
    if args.jacobian:
        _jacobian_rows(args.batches, args.repeats)
        return
    print(f"{'model':<26} {'filter':<6} {'B':>6} {'public us':>10} {'public upd/s':>13} {'unchecked us':>13} "
          f"{'filterpy upd/s':>15} {'ratio':>7}")
    cases = [("double-integrator", "inverse"), ("double-integrator", "mass"), ("planar-manipulation", "mass")]
    for name, form in cases:
        sc = tb.default_scenario(name).replace(model_options={"param_form": form})
        model = sc.make_model()
        variants = [(f, model, f) for f in args.filters]
        if name == "double-integrator":  # the EKF on autograd's Jacobian: the model without its closed form
            variants.append(("ekf", _autograd_variant(model), "ekf/ag"))
        for fname, fmodel, flabel in variants:
            public = make_filter(fname, fmodel)
            fast = make_filter(fname, fmodel, validate=False)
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

                tc = _median_time(lambda: public.step(b, u, o), reps)
                t = _median_time(run_fast, reps)
                fp = ratio = ""
                if name == "double-integrator":
                    nfp = min(B, args.filterpy_rows)
                    step = (_filterpy_ukf_1d(b[:nfp], u[:nfp], o[:nfp], model, public.config) if fname == "ukf"
                            else _filterpy_1d(b[:nfp], u[:nfp], o[:nfp], model))
                    if step is not None:
                        try:
                            tf = _median_time(step, 3) / nfp  # per belief
                            fp = f"{1 / tf:.3g}"
                            ratio = f"{(B / tc) * tf:.1f}x"
                        except np.linalg.LinAlgError:  # filterpy's UKF on m: sigma points cross m <= 0
                            fp = "fails"
                label = f"{name} ({form})"
                print(f"{label:<26} {flabel:<6} {B:>6} {tc * 1e6:>10.0f} {B / tc:>13.3g} {t * 1e6:>13.0f} {fp:>15} "
                      f"{ratio:>7}", flush=True)


if __name__ == "__main__":
    main()
