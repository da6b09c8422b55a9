import math

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

import torchbamdp as tb
from torchbamdp import Belief
from torchbamdp.filters import EKF, EKFConfig
from torchbamdp.models import DoubleIntegrator1D, PlanarManipulation
from helpers import DT, make_spring

f64 = torch.float64


def _numpy_kf(A, Bm, C, Q, R, x, P, us, os):
    out = []
    for u, o in zip(us, os):
        x = A @ x + Bm @ u
        P = A @ P @ A.T + Q
        S = C @ P @ C.T + R
        K = P @ C.T @ np.linalg.inv(S)
        x = x + K @ (o - C @ x)
        P = (np.eye(len(x)) - K @ C) @ P
        out.append((x.copy(), P.copy()))
    return out


def test_ekf_equals_exact_kalman_filter_on_a_linear_model():
    k = 4.0
    model = make_spring(param_drift_std=0.0, measurement_noise_std=0.05)
    ekf = EKF(model)
    g = torch.Generator().manual_seed(0)
    A = np.array([[1, DT], [-DT * k, 1]])
    Bm = np.array([[0.0], [DT]])
    C = np.array([[1.0, 0.0]])
    Q = np.eye(2) * 0.01**2
    R = np.eye(1) * 0.05**2
    x0 = np.array([1.0, -0.5])
    P0 = np.array([[0.3, 0.05], [0.05, 0.2]])
    us = torch.randn(25, 1, generator=g, dtype=f64)
    os = torch.randn(25, 1, generator=g, dtype=f64)
    ref = _numpy_kf(A, Bm, C, Q, R, x0, P0, us.numpy(), os.numpy())
    cov = torch.zeros(1, 3, 3, dtype=f64)
    cov[0, :2, :2] = torch.tensor(P0)
    b = Belief(torch.tensor([[1.0, -0.5, k]], dtype=f64), cov)  # the parameter is known exactly
    for t in range(25):
        b = ekf.step(b, us[t:t + 1], os[t:t + 1])
        np.testing.assert_allclose(b.mean[0, :2].numpy(), ref[t][0], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(b.cov[0, :2, :2].numpy(), ref[t][1], rtol=1e-9, atol=1e-12)
        assert b.mean[0, 2].item() == k and b.cov[0, 2].abs().max().item() == 0.0


def _random_beliefs(model, batch, gen):
    s = model.s_dim
    a = torch.randn(batch, s, s, generator=gen, dtype=f64) * 0.3
    cov = a @ a.transpose(1, 2) + 0.05 * torch.eye(s, dtype=f64)
    mean = torch.randn(batch, s, generator=gen, dtype=f64)
    lb = torch.where(torch.isfinite(model.param_lower), model.param_lower, torch.zeros_like(model.param_lower))
    mean[:, model.x_dim:] = lb + 2.0 + torch.rand(batch, model.p_dim, generator=gen, dtype=f64)
    return Belief(mean, cov)


def _random_step_inputs(model, batch, gen, *, u_scale=1.0):
    """A random belief (B, S), action (B, U) and observation (B, Z), drawn in that order from ``gen``."""
    b = _random_beliefs(model, batch, gen)
    u = torch.randn(batch, model.u_dim, generator=gen, dtype=f64) * u_scale
    o = torch.randn(batch, model.z_dim, generator=gen, dtype=f64)
    return b, u, o


@pytest.mark.parametrize("make", [DoubleIntegrator1D, PlanarManipulation, make_spring])
def test_batch_rows_are_independent_and_b1_equals_b16384(make, gen):
    model = make(measurement_noise_std=0.1) if make is not make_spring else make()
    ekf = EKF(model)
    big = 16384 if make is DoubleIntegrator1D else 2048
    b, u, o = _random_step_inputs(model, big, gen, u_scale=5)
    nb, inn = ekf.step_with_innovation(b, u, o)
    for row in (0, 17, big - 1):
        one, inn1 = ekf.step_with_innovation(b[row], u[row:row + 1], o[row:row + 1])
        torch.testing.assert_close(one.mean, nb.mean[row:row + 1], rtol=1e-11, atol=1e-11)
        torch.testing.assert_close(one.cov, nb.cov[row:row + 1], rtol=1e-11, atol=1e-11)
        torch.testing.assert_close(inn1.log_likelihood, inn.log_likelihood[row:row + 1], rtol=1e-11, atol=1e-11)
    # changing other rows changes nothing in row 0
    o2 = o.clone()
    o2[1:] += 100.0
    torch.testing.assert_close(ekf.step(b, u, o2).mean[0], nb.mean[0], rtol=0, atol=0)


def test_filter_is_pure_and_covariances_symmetric(gen):
    model = PlanarManipulation(measurement_noise_std=0.05)
    ekf = EKF(model)
    b, u, o = _random_step_inputs(model, 8, gen)
    mean0, cov0 = b.mean.clone(), b.cov.clone()
    nb = ekf.step(b, u, o)
    assert torch.equal(b.mean, mean0) and torch.equal(b.cov, cov0)
    assert torch.equal(nb.cov, nb.cov.transpose(1, 2))
    assert float(torch.linalg.eigvalsh(nb.cov).min()) > 0
    assert not any(k.startswith("_last") for k in vars(ekf))


def test_log_likelihood_equals_gaussian_density(gen):
    model = DoubleIntegrator1D(measurement_noise_std=0.2)
    ekf = EKF(model)
    b, u, o = _random_step_inputs(model, 4, gen)
    _, inn = ekf.update_with_innovation(b, u, o)
    H = torch.eye(2, 3, dtype=f64)
    for i in range(4):
        S = (H @ b.cov[i] @ H.T + 0.04 * torch.eye(2, dtype=f64)).numpy()
        expect = multivariate_normal(mean=b.mean[i, :2].numpy(), cov=S).logpdf(o[i].numpy())
        assert inn.log_likelihood[i].item() == pytest.approx(expect, rel=1e-10)


def test_gradcheck_through_predict_and_update():
    model = DoubleIntegrator1D(measurement_noise_std=0.3)
    sigma = torch.tensor([0.2], dtype=f64, requires_grad=True)
    rstd = torch.tensor([0.3, 0.25], dtype=f64, requires_grad=True)
    gen = torch.Generator().manual_seed(5)
    b = _random_beliefs(model, 2, gen)
    a = torch.randn(2, 3, 3, generator=gen, dtype=f64) * 0.3
    u = torch.randn(2, 1, generator=gen, dtype=f64, requires_grad=True)
    o = torch.randn(2, 2, generator=gen, dtype=f64, requires_grad=True)
    mean = b.mean.clone().requires_grad_()
    chol = a.requires_grad_()

    def fn(mean, chol, u, o, sigma, rstd):
        model.process_noise_std = sigma.expand(2)
        model.measurement_noise_std = rstd
        cov = chol @ chol.transpose(1, 2) + 0.1 * torch.eye(3, dtype=f64)
        nb, inn = EKF(model).step_with_innovation(Belief(mean, cov), u, o)
        return nb.mean, nb.cov, inn.log_likelihood

    assert torch.autograd.gradcheck(fn, (mean, chol, u, o, sigma, rstd))


def test_gradcheck_planar_step():
    model = PlanarManipulation(measurement_noise_std=0.3)
    gen = torch.Generator().manual_seed(6)
    b = _random_beliefs(model, 1, gen)
    mean = b.mean.clone().requires_grad_()
    u = (5 * torch.randn(1, 3, generator=gen, dtype=f64)).requires_grad_()
    o = torch.randn(1, 9, generator=gen, dtype=f64)

    def fn(mean, u):
        nb = EKF(model).step(Belief(mean, b.cov), u, o)
        return nb.mean, nb.cov

    assert torch.autograd.gradcheck(fn, (mean, u))


def test_bound_modes_project_and_clamp():
    model = DoubleIntegrator1D()
    cov = torch.tensor([[[1.0, 0.0, 0.5], [0.0, 1.0, 0.0], [0.5, 0.0, 2.0]]], dtype=f64)
    mean = torch.tensor([[0.0, 0.0, 0.2]], dtype=f64)  # mass below its bound 1.0
    proj = EKF(model).apply_bounds(mean, cov)
    assert proj[0, 2].item() == 1.0
    assert proj[0, 0].item() == pytest.approx(0.0 - 0.5 * (0.2 - 1.0) / 2.0)  # correlated state moved
    assert proj[0, 1].item() == 0.0
    clamp = EKF(model, EKFConfig(bound_mode="clamp")).apply_bounds(mean, cov)
    assert clamp.tolist() == [[0.0, 0.0, 1.0]]
    assert EKF(model, EKFConfig(bound_mode="none")).apply_bounds(mean, cov) is mean
    # more rows than the numpy test takes (filters/gaussian.py): the torch test, the same projection per row
    big = EKF(model).apply_bounds(mean.expand(16, 3).clone(), cov.expand(16, 3, 3).clone())
    assert torch.equal(big, proj.expand(16, 3))
    inside = torch.tensor([[0.0, 0.0, 1.5]], dtype=f64)
    assert EKF(model).apply_bounds(inside, cov) is inside


def test_update_keeps_mass_at_or_above_bound(gen):
    model = DoubleIntegrator1D()
    ekf = EKF(model)
    b = Belief(torch.tensor([[0.0, 0.0, 1.5]], dtype=f64), torch.diag(torch.tensor([[1e-4, 1e-4, 10.0]], dtype=f64)[0])[None])
    u = torch.tensor([[300.0]], dtype=f64)
    o = torch.tensor([[50.0, 1.0]], dtype=f64)  # huge velocity: says the mass is tiny
    nb = ekf.step(b, u, o)
    assert nb.mean[0, 2].item() == 1.0


@pytest.mark.parametrize("case,pattern", [
    ("mean_shape", r"belief.mean: expected shape \(B, 3\), got \(2, 4\)"),
    ("u_shape", r"u: expected shape \(2, 1\), got \(2, 2\)"),
    ("o_shape", r"o: expected shape \(2, 2\), got \(3, 2\)"),
    ("asym", r"belief.cov: expected symmetric matrices"),
    ("not_psd", r"belief.cov: expected positive semi-definite"),
    ("nan", r"belief.mean: expected finite values, got nan"),
    ("below", r"parameter 'm' must be >= its lower bound 1.0, got 0.5"),
    ("u_nan", r"u: expected finite values"),
    ("cov_batch", r"belief.cov: expected shape \(2, 3, 3\), got \(1, 3, 3\)"),
    ("not_belief", r"belief: expected a torchbamdp.Belief"),
])
def test_bad_input_raises_value_error_naming_the_argument(case, pattern):
    model = DoubleIntegrator1D()
    ekf = EKF(model)
    mean = torch.tensor([[0.0, 1.0, 5.0], [0.0, 1.0, 5.0]], dtype=f64)
    cov = torch.eye(3, dtype=f64).expand(2, 3, 3).clone()
    u = torch.zeros(2, 1, dtype=f64)
    o = torch.zeros(2, 2, dtype=f64)
    with pytest.raises(ValueError, match=pattern):
        if case == "mean_shape":
            ekf.step(Belief(torch.zeros(2, 4, dtype=f64), torch.eye(4, dtype=f64).expand(2, 4, 4)), u, o)
        elif case == "u_shape":
            ekf.step(Belief(mean, cov), torch.zeros(2, 2, dtype=f64), o)
        elif case == "o_shape":
            ekf.step(Belief(mean, cov), u, torch.zeros(3, 2, dtype=f64))
        elif case == "asym":
            c = cov.clone(); c[0, 0, 1] = 0.5
            ekf.step(Belief(mean, c), u, o)
        elif case == "not_psd":
            c = cov.clone(); c[1, 2, 2] = -1.0
            ekf.step(Belief(mean, c), u, o)
        elif case == "nan":
            m = mean.clone(); m[1, 0] = math.nan
            ekf.step(Belief(m, cov), u, o)
        elif case == "below":
            m = mean.clone(); m[1, 2] = 0.5
            ekf.predict(Belief(m, cov), u)
        elif case == "u_nan":
            ekf.predict(Belief(mean, cov), torch.full((2, 1), math.nan, dtype=f64))
        elif case == "cov_batch":
            Belief(mean, cov[:1])
        elif case == "not_belief":
            ekf.predict((mean, cov), u)


def test_bad_ekf_config():
    with pytest.raises(ValueError, match="bound_mode"):
        EKFConfig(bound_mode="reflect")
    with pytest.raises(ValueError, match="min_measurement_var"):
        EKFConfig(min_measurement_var=-1.0)


def test_scenario_prior_and_truth(gen):
    assert tb.default_scenario().model_options["param_form"] == "inverse"
    sc = tb.Scenario()  # the paper's mass form
    b = sc.initial_belief(3)
    assert b.mean[0].tolist() == [0.0, 10.0, 5.0]
    assert b.cov[0].diagonal().tolist() == pytest.approx([0.0, 0.0, 10.0])
    s = sc.sample_true_state(4000, generator=gen)
    assert float(s[:, 2].min()) == 1.0  # held at the bound
    unclamped = s[:, 2][s[:, 2] > 1.0]
    assert abs(float(s[:, 2].median()) - 5.0) < 0.25
    assert unclamped.numel() > 3000


def test_valid_gaussian_rows_matches_the_checker():
    from torchbamdp.shapes import check_symmetric_psd, valid_gaussian_rows

    cov = torch.eye(3, dtype=f64).repeat(4, 1, 1)
    cov[1, 2, 2] = -1.0  # not PSD
    cov[2, 0, 1] = 0.5  # not symmetric
    cov[3, 1, 1] = math.nan
    mean = torch.zeros(4, 3, dtype=f64)
    assert valid_gaussian_rows(mean, cov).tolist() == [True, False, False, False]
    check_symmetric_psd("c", cov[:1])
    for i in (1, 2, 3):
        with pytest.raises(ValueError):
            check_symmetric_psd("c", cov[i:i + 1])


def test_noise_caches_follow_changes_to_the_model(gen):
    model = DoubleIntegrator1D(measurement_noise_std=0.1)
    ekf = EKF(model)
    b, u, o = _random_step_inputs(model, 3, gen)
    first = ekf.step(b, u, o)
    model.measurement_noise_std.fill_(0.5)  # in place: the cached R must not be reused
    model.process_noise_std = torch.tensor([0.3, 0.3], dtype=f64)  # a new tensor object
    changed = ekf.step(b, u, o)
    fresh = EKF(model).step(b, u, o)
    torch.testing.assert_close(changed.cov, fresh.cov, rtol=0, atol=0)
    assert not torch.allclose(changed.cov, first.cov)
