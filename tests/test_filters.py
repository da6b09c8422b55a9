"""UKF and iterated EKF: exact Kalman filter on a linear model, filterpy's UKF, the MAP fixed point, gradients,
input handling; inverse parameter forms; the consistency harness."""

import math

import numpy as np
import pytest
import torch

import torchbamdp as tb
from torchbamdp import Belief
from torchbamdp.filters import EKF, UKF, IEKFConfig, IteratedEKF, UKFConfig, make_filter
from torchbamdp.models import DoubleIntegrator1D, LinearGaussianModel, PlanarManipulation

f64 = torch.float64
DT = 0.05
FILTER_CLASSES = [EKF, IteratedEKF, UKF]


def _random_belief(model, batch, gen, *, spread=0.3, offset=2.0):
    s = model.s_dim
    a = torch.randn(batch, s, s, generator=gen, dtype=f64) * spread
    cov = a @ a.transpose(1, 2) + 0.05 * torch.eye(s, dtype=f64)
    mean = torch.randn(batch, s, generator=gen, dtype=f64)
    lb = torch.where(torch.isfinite(model.param_lower), model.param_lower, torch.zeros_like(model.param_lower))
    mean[:, model.x_dim:] = lb + offset + torch.rand(batch, model.p_dim, generator=gen, dtype=f64)
    return Belief(mean, cov)


def _affine_model():
    """x' = A x + B(p) u, o = C x + D(p) u with B, D linear in p: for a given u the augmented system in
    (x, p) is exactly linear, so every filter must equal the exact Kalman filter, parameter included."""
    def Bp(p):
        z = torch.zeros_like(p[:, 0])
        return torch.stack([torch.stack([z], -1), torch.stack([DT * p[:, 0]], -1)], -2)

    def Dp(p):
        return (0.5 * p[:, 0]).view(-1, 1, 1)

    A = torch.tensor([[1.0, DT], [-0.2, 0.98]], dtype=f64)
    C = torch.tensor([[1.0, 0.0]], dtype=f64)
    return LinearGaussianModel(A, Bp, C, Dp, state_names=("q", "qdot"), param_names=("k",),
                               action_names=("f",), observation_names=("q",), dt=DT, u_max=10.0,
                               process_noise_std=0.05, measurement_noise_std=0.1, param_drift_std=0.01)


def _exact_kf(x, P, us, os):
    A = np.array([[1.0, DT], [-0.2, 0.98]])
    Q = np.diag([0.05**2, 0.05**2, 0.01**2])
    R = np.array([[0.1**2]])
    out = []
    for u, o in zip(us, os):
        F = np.eye(3)
        F[:2, :2] = A
        F[1, 2] = DT * u[0]
        x = F @ x
        P = F @ P @ F.T + Q
        H = np.array([[1.0, 0.0, 0.5 * u[0]]])
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (o - H @ x)
        P = (np.eye(3) - K @ H) @ P
        out.append((x.copy(), P.copy()))
    return out


@pytest.mark.parametrize("cls", FILTER_CLASSES)
def test_every_filter_equals_the_exact_kalman_filter_on_a_linear_model(cls):
    model = _affine_model()
    f = cls(model)
    g = torch.Generator().manual_seed(2)
    us = 3 * torch.randn(20, 1, generator=g, dtype=f64)
    os = torch.randn(20, 1, generator=g, dtype=f64)
    x0 = np.array([0.5, -0.2, 1.3])
    P0 = np.array([[0.3, 0.05, 0.02], [0.05, 0.2, -0.03], [0.02, -0.03, 0.5]])
    ref = _exact_kf(x0, P0, us.numpy(), os.numpy())
    b = Belief(torch.tensor(x0)[None], torch.tensor(P0)[None])
    for t in range(20):
        b = f.step(b, us[t:t + 1], os[t:t + 1])
        np.testing.assert_allclose(b.mean[0].numpy(), ref[t][0], rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(b.cov[0].numpy(), ref[t][1], rtol=1e-8, atol=1e-11)


def _filterpy_ukf(model, alpha, beta, kappa, x, P, Q, R):
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    def fx(xv, dt, u):
        return model.dynamics(torch.tensor(xv)[None], torch.tensor(u)[None])[0].numpy()

    def hx(xv, u):
        return model.observe(torch.tensor(xv)[None], torch.tensor(u)[None])[0].numpy()

    pts = MerweScaledSigmaPoints(model.s_dim, alpha=alpha, beta=beta, kappa=kappa)
    ukf = UnscentedKalmanFilter(dim_x=model.s_dim, dim_z=model.z_dim, dt=model.dt, hx=hx, fx=fx, points=pts)
    ukf.x, ukf.P, ukf.Q, ukf.R = x.copy(), P.copy(), Q, R
    return ukf, pts


@pytest.mark.parametrize("make,alpha,kappa", [(DoubleIntegrator1D, 1.0, 0.0), (DoubleIntegrator1D, 0.1, 1.0),
                                              (PlanarManipulation, 0.5, 0.0), (PlanarManipulation, 1e-3, 0.0)])
def test_ukf_equals_filterpy_with_the_same_sigma_points(make, alpha, kappa):
    """filterpy's UnscentedKalmanFilter with MerweScaledSigmaPoints(alpha, beta=2, kappa). Our update draws
    sigma points from the belief it is given; filterpy 2.0's predict redraws its points from the predicted
    (x, P) too, and we set them explicitly before each update so that the comparison is like for like."""
    model = make(measurement_noise_std=0.2)
    ukf_t = UKF(model, UKFConfig(alpha=alpha, kappa=kappa))
    g = torch.Generator().manual_seed(7)
    b = _random_belief(model, 1, g, spread=0.1, offset=4.0)  # sigma points stay clear of the bounds
    Q = model.process_noise_cov().numpy()
    R = ukf_t.measurement_cov().numpy()
    k = 1.0 if alpha >= 0.1 else 1e4  # alpha = 1e-3: weights ~ 1e6 of both signs cancel, rounding grows
    ukf, pts = _filterpy_ukf(model, alpha, 2.0, kappa, b.mean[0].numpy(), b.cov[0].numpy(), Q, R)
    for t in range(5):
        u = 2 * torch.randn(1, model.u_dim, generator=g, dtype=f64)
        o = model.observe(b.mean, u) + 0.2 * torch.randn(1, model.z_dim, generator=g, dtype=f64)
        ukf.predict(u=u[0].numpy())
        pb = ukf_t.predict(b, u)
        np.testing.assert_allclose(pb.mean[0].numpy(), ukf.x, rtol=1e-9 * k, atol=1e-10 * k)
        np.testing.assert_allclose(pb.cov[0].numpy(), ukf.P, rtol=1e-7 * k, atol=1e-9 * k)
        ukf.sigmas_f = pts.sigma_points(ukf.x, ukf.P)
        ukf.update(o[0].numpy(), u=u[0].numpy())
        b, inn = ukf_t.update_with_innovation(pb, u, o)
        np.testing.assert_allclose(b.mean[0].numpy(), ukf.x, rtol=1e-8 * k, atol=1e-9 * k)
        np.testing.assert_allclose(b.cov[0].numpy(), ukf.P, rtol=1e-6 * k, atol=1e-9 * k)
        np.testing.assert_allclose(inn.cov[0].numpy(), ukf.S, rtol=1e-7 * k, atol=1e-10 * k)
        assert inn.log_likelihood[0].item() == pytest.approx(ukf.log_likelihood, rel=1e-7 * k)


def test_iekf_update_is_the_map_estimate_and_one_iteration_is_the_ekf(gen):
    """The Gauss-Newton fixed point minimises (o - h(s))^T R^-1 (o - h(s)) + (s - m)^T P^-1 (s - m)."""
    from scipy.optimize import minimize

    model = PlanarManipulation(measurement_noise_std=0.3)
    b = _random_belief(model, 3, gen, spread=0.15, offset=3.0)
    u = 20 * torch.randn(3, 3, generator=gen, dtype=f64)
    s_true = b.mean + (torch.linalg.cholesky(b.cov) @ torch.randn(3, 11, 1, generator=gen, dtype=f64))[..., 0]
    o = model.observe(s_true, u)
    cfg = IEKFConfig(iterations=50, tol=1e-13, bound_mode="none")
    post = IteratedEKF(model, cfg).update(b, u, o)
    R = 0.09 * np.eye(9)
    for i in range(3):
        m, Pi = b.mean[i].numpy(), np.linalg.inv(b.cov[i].numpy())

        def cost(s):
            r = o[i].numpy() - model.observe(torch.tensor(s)[None], u[i:i + 1])[0].numpy()
            d = s - m
            return r @ np.linalg.solve(R, r) + d @ Pi @ d

        ref = minimize(cost, m, method="BFGS", options={"gtol": 1e-10, "maxiter": 10000}).x
        assert cost(post.mean[i].numpy()) <= cost(ref) + 1e-7
        np.testing.assert_allclose(post.mean[i].numpy(), ref, atol=2e-4)
    one = IteratedEKF(model, IEKFConfig(iterations=1)).step(b, u, o)
    ekf = EKF(model).step(b, u, o)
    torch.testing.assert_close(one.mean, ekf.mean, rtol=0, atol=0)
    torch.testing.assert_close(one.cov, ekf.cov, rtol=0, atol=0)


@pytest.mark.parametrize("cls", [UKF, IteratedEKF])
def test_batch_rows_are_independent(cls, gen):
    model = PlanarManipulation(measurement_noise_std=0.1)
    f = cls(model)
    b = _random_belief(model, 256, gen)
    u = 5 * torch.randn(256, 3, generator=gen, dtype=f64)
    o = torch.randn(256, 9, generator=gen, dtype=f64)
    nb, inn = f.step_with_innovation(b, u, o)
    for row in (0, 101, 255):
        one, inn1 = f.step_with_innovation(b[row], u[row:row + 1], o[row:row + 1])
        torch.testing.assert_close(one.mean, nb.mean[row:row + 1], rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(one.cov, nb.cov[row:row + 1], rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(inn1.nis, inn.nis[row:row + 1], rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("cls,config", [(UKF, UKFConfig(alpha=0.7)), (IteratedEKF, IEKFConfig(iterations=3, tol=0.0))])
def test_gradcheck_planar_step(cls, config):
    model = PlanarManipulation(measurement_noise_std=0.3)
    gen = torch.Generator().manual_seed(6)
    b = _random_belief(model, 1, gen, spread=0.1, offset=3.0)
    mean = b.mean.clone().requires_grad_()
    u = (5 * torch.randn(1, 3, generator=gen, dtype=f64)).requires_grad_()
    o = model.observe(b.mean, u.detach()) + 0.3 * torch.randn(1, 9, generator=gen, dtype=f64)

    def fn(mean, u):
        nb, inn = cls(model, config).step_with_innovation(Belief(mean, b.cov), u, o)
        return nb.mean, nb.cov, inn.log_likelihood

    assert torch.autograd.gradcheck(fn, (mean, u))


def test_ukf_gradcheck_through_noise_levels():
    model = DoubleIntegrator1D(measurement_noise_std=0.3)
    sigma = torch.tensor([0.2], dtype=f64, requires_grad=True)
    gen = torch.Generator().manual_seed(5)
    b = _random_belief(model, 2, gen, offset=3.0)
    u = torch.randn(2, 1, generator=gen, dtype=f64, requires_grad=True)
    o = torch.randn(2, 2, generator=gen, dtype=f64)

    def fn(u, sigma):
        model.process_noise_std = sigma.expand(2)
        return UKF(model).step(b, u, o).cov

    assert torch.autograd.gradcheck(fn, (u, sigma))


@pytest.mark.parametrize("name", ["ekf", "iekf", "ukf"])
def test_inputs_promoted_empty_batch_and_bound_mode_none(name, gen):
    model = DoubleIntegrator1D(measurement_noise_std=0.1)
    f = make_filter(name, model)
    b = _random_belief(model, 4, gen)
    u = torch.randn(4, 1, generator=gen, dtype=f64)
    o = torch.randn(4, 2, generator=gen, dtype=f64)
    ref = f.step(b, u, o)
    low = f.step(b.to(torch.float32), u.float(), o.float())  # promoted to the model's float64
    assert low.mean.dtype == f64
    torch.testing.assert_close(low.mean, ref.mean, rtol=1e-5, atol=1e-5)
    e, inn = f.step_with_innovation(b[:0], u[:0], o[:0])
    assert e.mean.shape == (0, 3) and inn.nis.shape == (0,)
    with pytest.raises(ValueError, match=r"u: expected a tensor on the model's device cpu, got meta"):
        f.step(b, u.to("meta"), o)
    with pytest.raises(ValueError, match=r"o: expected a real tensor"):
        f.step(b, u, o.to(torch.complex128))
    free = make_filter(name, model, bound_mode="none")
    push = Belief(torch.tensor([[0.0, 0.0, 1.5]], dtype=f64), torch.diag(torch.tensor([1e-4, 1e-4, 10.0], dtype=f64))[None])
    big_u, fast = torch.tensor([[300.0]], dtype=f64), torch.tensor([[50.0, 1.0]], dtype=f64)
    if name != "ukf":  # (the UKF's sigma points would cross m = 0 at this prior)
        nb = free.step(push, big_u, fast)  # says the mass is tiny: below its bound without projection
        assert nb.mean[0, 2].item() < 1.0
        free.step(nb, big_u, fast)  # accepts its own output
    below = Belief(torch.tensor([[0.0, 0.0, 0.8]], dtype=f64), 1e-3 * torch.eye(3, dtype=f64)[None])
    free.step(free.step(below, u[:1], o[:1]), u[:1], o[:1])
    with pytest.raises(ValueError, match="must be >= its lower bound"):
        f.step(below, u[:1], o[:1])
    assert make_filter(name, model).step(push, big_u, fast).mean[0, 2].item() == pytest.approx(1.0)


def test_inverse_form_upper_bound_is_projected():
    model = DoubleIntegrator1D(param_form="inverse")
    for name in ("ekf", "ukf"):
        f = make_filter(name, model)
        push = Belief(torch.tensor([[0.0, 0.0, 0.7]], dtype=f64),
                      torch.diag(torch.tensor([1e-4, 1e-4, 0.1], dtype=f64))[None])
        u = torch.tensor([[300.0]], dtype=f64)
        o = model.observe(model.dynamics(torch.tensor([[0.0, 0.0, 1.5]], dtype=f64), u), u)  # as if m = 2/3
        nb = f.step(push, u, o)
        assert nb.mean[0, 2].item() == pytest.approx(1.0)  # theta <= 1 / mass_lower


# ----- inverse parameter forms ------------------------------------------------------------------------
@pytest.mark.parametrize("make,inv", [(DoubleIntegrator1D, (0,)), (PlanarManipulation, (0, 2))])
def test_inverse_form_has_the_same_physics(make, inv, gen):
    mass, theta = make(), make(param_form="inverse")
    b = _random_belief(mass, 16, gen)
    u = 20 * torch.randn(16, mass.u_dim, generator=gen, dtype=f64)
    s_inv = b.mean.clone()
    for i in inv:
        s_inv[:, mass.x_dim + i] = 1.0 / b.mean[:, mass.x_dim + i]
    X = mass.x_dim
    torch.testing.assert_close(theta.dynamics(s_inv, u)[:, :X], mass.dynamics(b.mean, u)[:, :X], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(theta.observe(s_inv, u), mass.observe(b.mean, u), rtol=1e-12, atol=1e-12)
    assert all(theta.param_lower[i] == 0 and theta.param_upper[i] == 1.0 for i in inv)
    tb.models.check_model(theta)


def test_inverse_prior_true_parameters_and_reporting(gen):
    sc = tb.default_scenario().replace(model_options={"param_form": "inverse"})
    model = sc.make_model()
    s = sc.sample_true_state(200000, generator=gen, model=model)
    theta = s[:, 2]
    assert float(theta.max()) == 1.0 and float(theta.min()) > 0  # 1 / max(m, 1)
    b0 = sc.initial_belief(2)
    # the prior has the moments of the true theta (integration vs Monte Carlo)
    assert b0.mean[0, 2].item() == pytest.approx(float(theta.mean()), abs=3 * float(theta.std()) / math.sqrt(2e5))
    assert b0.cov[0, 2, 2].item() == pytest.approx(float(theta.var()), rel=0.02)
    # the same generator gives the mass form's masses, inverted
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    sm = tb.Scenario().sample_true_state(50, generator=g1)  # the mass form
    si = sc.sample_true_state(50, generator=g2, model=model)
    torch.testing.assert_close(si[:, 2], 1.0 / sm[:, 2])
    # drift mapped at the prior mean, reporting by the delta method
    assert model.param_drift_std.item() == pytest.approx(1e-3 / 25)
    mean = torch.tensor([[0.0, 0.0, 0.25]], dtype=f64)
    cov = torch.diag(torch.tensor([1.0, 1.0, 0.01], dtype=f64))[None]
    pm, ps = model.physical_params(mean, cov)
    assert pm.item() == pytest.approx(4.0) and ps.item() == pytest.approx(0.1 / 0.25**2)
    assert model.physical_param_names == ("m",) and model.param_names == ("inv_m",)


# ----- the closed loop trusts its filter ----------------------------------------------------------------
def test_closed_loop_flags_nis_outliers_and_one_filter_reaches_the_planner(tmp_path):
    from torchbamdp.experiments import make_planner
    from torchbamdp.planners import PositionController
    from torchbamdp.recording import load_runs, read_run

    sc = tb.default_scenario().replace(filter="ukf", model_options={"param_form": "inverse"})
    model = sc.make_model()
    flt = sc.make_filter(model)
    assert isinstance(flt, UKF) and flt.model is model
    mcts = make_planner("mcts", model, iterations=8, filter=flt)
    assert mcts.mdp.filter is flt
    tr = tb.simulate(sc, mcts, trials=2, steps=3, filter=flt, record=tmp_path / "a")
    assert tr.config["filter"]["class"] == "UKF" and tr.config["planner"]["filter"]["class"] == "UKF"
    with pytest.raises(ValueError, match="planner: its belief MDP filters with"):
        tb.simulate(sc, make_planner("mcts", model, iterations=8), trials=1, steps=1, record=False)
    # logs report the physical mass (1/theta) next to the filter's theta
    log = read_run(tr.log_paths[0])
    m, sd = model.physical_params(torch.tensor(log.means[-1:]), torch.tensor(log.covs[-1:]))
    assert log.physical["names"] == ["m"] and log.physical["mean"][-1, 0] == pytest.approx(m.item())
    assert log.physical["true"][0, 0] == pytest.approx(1.0 / log.states[0, 2])
    # a filter that believes the sensor is 100x better than it is: every innovation is an outlier, flagged
    # in update_ok and counted per trial, but the updates are kept (the belief is not the prediction)
    noisy = sc.replace(measurement_noise_std=1.0, filter="ekf")
    liar = EKF(noisy.replace(measurement_noise_std=0.01).make_model())
    tr = tb.simulate(noisy, PositionController(model), trials=3, steps=4, filter=liar, record=tmp_path / "b")
    assert not bool(tr.update_ok.any())
    pred = liar.predict(Belief(tr.means[:, 0], tr.covs[:, 0]), tr.actions[:, 0])
    assert not torch.allclose(pred.mean, tr.means[:, 1])
    runs = load_runs(tmp_path / "b")
    assert runs.update_failures.tolist() == [4, 4, 4]
    assert load_runs(tmp_path / "a").update_failures.max() <= 1


def test_small_matrix_kernels_equal_torch_at_large_batch(gen):
    from torchbamdp.filters import smallmat

    for n in (1, 2, 3, 4):
        a = torch.randn(512, n, n, generator=gen, dtype=f64)
        S = a @ a.transpose(1, 2) + 0.1 * torch.eye(n, dtype=f64)
        S[7] = -S[7]  # not positive definite
        b = torch.randn(512, n, 3, generator=gen, dtype=f64)
        L, ok = smallmat.cholesky(S)
        Lt, info = torch.linalg.cholesky_ex(S)
        assert ok.tolist() == (info == 0).tolist() and not ok[7] and bool(torch.isnan(L[7]).any())
        good = ok.nonzero().squeeze(1)
        torch.testing.assert_close(L[good], Lt[good], rtol=1e-12, atol=1e-12)
        x = smallmat.solve_upper_t(L[good], smallmat.solve_lower(L[good], b[good]))
        torch.testing.assert_close(x, torch.linalg.solve(S[good], b[good]), rtol=1e-9, atol=1e-9)


# ----- consistency (statistics against their distribution) ----------------------------------------------
def test_default_1d_filter_is_consistent_and_the_mass_ekf_is_not():
    """The closed-loop harness on the default 1D scenario (EKF on 1/m): parameter errors beyond 3 std stay
    near the Gaussian 0.27% and the mean NEES near its dof 1; the paper's EKF on m is far outside both."""
    from torchbamdp.filters import consistency

    df = consistency(tb.default_scenario(), trials=2000, steps=10, seed=3)
    assert list(df.columns[:6]) == ["t", "nees_mean", "nees_median", "nees_lo", "nees_hi", "nees_out"]
    assert df.err3.max() <= 0.01 and df.invalid.sum() == 0
    # (the first innovation is heavier, NIS mean 2.5: 10% of the true masses sit at the bound, theta = 1)
    assert df.nees_mean.between(0.85, 1.15).all() and df.nis_mean.iloc[1:].between(1.8, 2.2).all()
    assert df.nees_lo.iloc[0] == pytest.approx(1 - 1.96 * math.sqrt(2 / 2000), abs=2e-3)  # chi2(2000)/2000
    mass = consistency(tb.Scenario(), "ekf", trials=2000, steps=10, seed=3)
    assert mass.err3.iloc[-1] > 0.1 and mass.nees_mean.iloc[-1] > 10


def test_g_samples_observations_the_default_filter_expects():
    """NIS of the observations that the belief MDP G samples at the initial belief (dof 2): the paper's EKF
    on m sees 7.4 on average (7.5 measured independently), the default EKF on 1/m about 2."""
    from torchbamdp.random import RowRNG

    nis = {}
    for name, sc in (("mass", tb.Scenario()), ("inverse", tb.default_scenario())):
        model = sc.make_model()
        f = sc.make_filter(model)
        B = 20000
        b = sc.initial_belief(B)
        u = torch.full((B, 1), -40.0, dtype=f64)
        _, o = tb.BeliefMDP(model, f).sample_transition(b.mean, b.cov, u, RowRNG.from_generator(
            torch.Generator().manual_seed(0), B), (0,))
        pm, pc = f._predict(b.mean, b.cov, u)
        nis[name] = float(f._update(pm, pc, u, o, innovation=True)[2].nis.mean())
    assert nis["mass"] > 5 and 1.85 < nis["inverse"] < 2.15


@pytest.mark.slow
def test_default_1d_filter_meets_the_issue_targets_at_b20000():
    """The consistency target: masses from the prior, B = 20000: share of |error| > 3 std <= 1% at t = 1, 10, 100."""
    from torchbamdp.filters import consistency

    df = consistency(tb.default_scenario(), trials=20000, steps=100)
    assert all(df.err3.iloc[t - 1] <= 0.01 for t in (1, 10, 100)) and df.invalid.sum() == 0


def test_ukf_sigma_factor_when_eigh_fails_on_one_row_keeps_the_others(monkeypatch):
    # The UKF's last-resort factor (eigenvalue square root, shared with the belief MDP's sampling factor:
    # smallmat.eig_root) works row by row: a row whose eigh does not converge gets NaN points, every other row
    # its own factor (before, one failing row turned every row of the eigh branch to NaN).
    from torchbamdp.filters import ukf as ukf_mod
    from helpers import EIGH_FAIL_MARKER, fail_eigh_on_marker
    fail_eigh_on_marker(monkeypatch)
    cov = torch.eye(3, dtype=torch.float64).repeat(4, 1, 1)
    cov[1] = torch.diag(torch.tensor([2.0, -1.0, 1.0], dtype=torch.float64))  # not PSD: the eigh branch
    cov[2] = cov[1].clone()
    cov[2, 0, 0] = EIGH_FAIL_MARKER  # the eigh branch, and eigh "fails" on it
    cov[3, 0, 0] = float("inf")  # not finite: not finite points
    L = ukf_mod._sqrt_psd(cov)
    torch.testing.assert_close(L[0], torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(L[1] @ L[1].T, torch.diag(torch.tensor([2.0, 0.0, 1.0], dtype=torch.float64)))
    assert torch.isnan(L[2]).all() and not torch.isfinite(L[3]).all()
