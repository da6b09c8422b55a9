"""The filters' fast paths against their general forms: the closed-form dynamics Jacobian against autograd,
the selection update (an observation Jacobian that picks states) against the matrix products, the UKF's
Kalman update for such observations against its sigma points, and the fused input check against the checks
one by one."""

import math

import pytest
import torch

from torchbamdp import Belief
from torchbamdp.filters import EKF, UKF, IteratedEKF, make_filter
from torchbamdp.filters import gaussian
from torchbamdp.filters.jacobian import dynamics_and_jacobian, value_and_jacobian
from torchbamdp.models import DoubleIntegrator1D, check_model
from torchbamdp.shapes import check_symmetric_psd

f64 = torch.float64
FORMS = [(pf, bf) for pf in ("mass", "inverse") for bf in ("paper", "physical")]


class _NoHook(DoubleIntegrator1D):
    """The same model without the closed form: the filters take autograd's Jacobian."""

    def dynamics_and_jacobian(self, s, u):
        return None


def _inputs(model, batch, gen, *, spread=0.4):
    """A belief inside the bounds with a full covariance, an action and an observation."""
    s = model.s_dim
    a = torch.randn(batch, s, s, generator=gen, dtype=f64) * spread
    cov = a @ a.transpose(1, 2) + 0.02 * torch.eye(s, dtype=f64)
    mean = torch.randn(batch, s, generator=gen, dtype=f64)
    lo, hi = model.param_lower, model.param_upper
    mid = torch.where(torch.isfinite(hi), 0.5 * (lo + hi), lo + 3.0)
    mean[:, model.x_dim:] = mid + 0.05 * torch.rand(batch, model.p_dim, generator=gen, dtype=f64)
    if model.param_form == "inverse":  # theta ~ 0.5 +- 0.03: rows and columns of the parameter scaled
        d = torch.ones(s, dtype=f64)
        d[model.x_dim:] = 0.03
        cov = d[:, None] * cov * d[None, :]
    u = 20 * torch.randn(batch, model.u_dim, generator=gen, dtype=f64)
    o = mean[:, :2] + torch.randn(batch, model.z_dim, generator=gen, dtype=f64)
    return Belief(mean, cov), u, o


def _close(a, b, tol=1e-12):
    torch.testing.assert_close(a, b, rtol=tol, atol=tol)


@pytest.mark.parametrize("param_form,b_form", FORMS)
def test_closed_form_jacobian_equals_autograd(param_form, b_form, gen):
    m = DoubleIntegrator1D(param_form=param_form, b_form=b_form)
    check_model(m)  # compares the hook with dynamics and autograd too
    b, u, _ = _inputs(m, 300, gen)
    value, jac = m.dynamics_and_jacobian(b.mean, u)
    ref_value, ref_jac = value_and_jacobian(m.dynamics, b.mean, u, 3)
    _close(value, ref_value)
    _close(jac, ref_jac)
    # differentiable like dynamics: its own derivatives are the true second derivatives
    s = b.mean[:3].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: m.dynamics_and_jacobian(x, u[:3]), (s,))


@pytest.mark.parametrize("param_form,b_form", FORMS)
@pytest.mark.parametrize("name", ["ekf", "iekf"])
@pytest.mark.parametrize("batch", [1, 300])
def test_filters_with_the_closed_form_equal_autograd(param_form, b_form, name, batch, gen):
    hook = make_filter(name, DoubleIntegrator1D(param_form=param_form, b_form=b_form, measurement_noise_std=0.1))
    auto = make_filter(name, _NoHook(param_form=param_form, b_form=b_form, measurement_noise_std=0.1))
    b, u, o = _inputs(hook.model, batch, gen)
    nb, inn = hook.step_with_innovation(b, u, o)
    rb, rinn = auto.step_with_innovation(b, u, o)
    _close(nb.mean, rb.mean)
    _close(nb.cov, rb.cov)
    _close(inn.log_likelihood, rinn.log_likelihood)


@pytest.mark.parametrize("cls", [EKF, IteratedEKF, UKF])
@pytest.mark.parametrize("param_form", ["mass", "inverse"])
@pytest.mark.parametrize("batch", [1, 300])
def test_selection_update_equals_the_general_update(cls, param_form, batch, gen, monkeypatch):
    # the torch paths (a few rows' compiled loops are compared with them in test_few_row_kernels_*)
    monkeypatch.setattr(gaussian, "FEW_ROWS", 0)
    model = DoubleIntegrator1D(param_form=param_form, measurement_noise_std=0.05)
    fast = cls(model)
    b, u, o = _inputs(model, batch, gen)
    pb = fast.predict(b, u)
    got = [fast.update_with_innovation(pb, u, o), fast.step_with_innovation(b, u, o)]
    assert fast._selection(b.mean, u, True)[1] == slice(0, 2)  # the 1D H = [I, 0] picks (v, p)
    monkeypatch.setattr(gaussian, "_selection_of", lambda H: None)  # the general update (products with H)
    general = cls(model)
    want = [general.update_with_innovation(pb, u, o), general.step_with_innovation(b, u, o)]
    assert general._selection(b.mean, u, True)[1] is None
    for (gb, gi), (wb, wi) in zip(got, want):
        if cls is UKF:  # the Kalman update against the sums over the sigma points: equal to rounding
            _close(gb.mean, wb.mean)
            _close(gb.cov, wb.cov)
            _close(gi.log_likelihood, wi.log_likelihood, 1e-11)
        else:  # the EKF's indexing is exact: the same bits as the products with H
            assert torch.equal(gb.mean, wb.mean) and torch.equal(gb.cov, wb.cov)
            assert torch.equal(gi.log_likelihood, wi.log_likelihood)


def test_selection_is_found_only_for_unit_rows():
    sel = gaussian._selection_of
    assert sel(torch.eye(2, 3, dtype=f64)) == slice(0, 2)
    assert sel(torch.eye(3, dtype=f64)[1:]) == slice(1, 3)
    assert sel(torch.eye(3, dtype=f64)[[2, 0]]).tolist() == [2, 0]
    assert sel(2 * torch.eye(2, 3, dtype=f64)) is None
    assert sel(torch.tensor([[1.0, 1.0, 0.0]], dtype=f64)) is None
    assert sel(torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=f64)) is None  # one state twice


def test_ukf_update_with_a_clamped_observed_parameter_keeps_the_sigma_points():
    class SeesMass(DoubleIntegrator1D):
        observation_names = ("v", "m")

        def observe(self, s, u):
            return s[:, [0, 2]]

    ukf = UKF(SeesMass(measurement_noise_std=0.1))
    mean = torch.tensor([[0.0, 0.0, 1.5]], dtype=f64)
    assert ukf._linear_selection(mean, torch.zeros(1, 1, dtype=f64), True) is None  # m is bounded: clamped
    assert UKF(SeesMass(measurement_noise_std=0.1), ukf.config_class(bound_mode="none"))._linear_selection(
        mean, torch.zeros(1, 1, dtype=f64), True).tolist() == [0, 2]


def test_a_bad_closed_form_names_the_model_method(gen):
    class BadShape(DoubleIntegrator1D):
        def dynamics_and_jacobian(self, s, u):
            value, jac = super().dynamics_and_jacobian(s, u)
            return value, jac[:, :2]

    class WrongJacobian(DoubleIntegrator1D):
        def dynamics_and_jacobian(self, s, u):
            value, jac = super().dynamics_and_jacobian(s, u)
            return value, 1.01 * jac

    b, u, o = _inputs(BadShape(), 4, gen)
    with pytest.raises(ValueError, match=r"BadShape\.dynamics_and_jacobian\(s, u\): expected \(value, jacobian\) "
                                         r"of shapes \(4, 3\) and \(4, 3, 3\).*got \(\(4, 3\), \(4, 2, 3\)\)"):
        EKF(BadShape()).step(b, u, o)
    with pytest.raises(ValueError, match=r"BadShape\.dynamics_and_jacobian"):
        dynamics_and_jacobian(BadShape(), b.mean, u)
    with pytest.raises(AssertionError, match=r"BadShape: dynamics_and_jacobian\(s, u\) must return"):
        check_model(BadShape())
    with pytest.raises(AssertionError, match=r"WrongJacobian: dynamics_and_jacobian's jacobian differs from "
                                             r"autograd's"):
        check_model(WrongJacobian())


def _old_check_raises(ekf, mean, cov, u):
    """The input checks of the previous revision, one by one (what the fused check must agree with)."""
    try:
        from torchbamdp.shapes import check_finite
        check_finite("belief.mean", mean)
        check_finite("belief.cov", cov)
        if not gaussian._psd_fast(cov, 1e-9):
            check_symmetric_psd("belief.cov", cov)
        check_finite("u", u)
        m = ekf.model
        for bound, sign in ((m.param_lower, 1.0), (m.param_upper, -1.0)):
            tol = 1e-12 * (1 + bound.abs().nan_to_num(posinf=0, neginf=0))
            if bool((sign * (mean[:, m.x_dim:] - bound) < -tol).any()):
                raise ValueError("bound")
    except ValueError:
        return True
    return False


@pytest.mark.parametrize("path", ["numpy", "torch"])
@pytest.mark.parametrize("param_form", ["mass", "inverse"])
def test_fused_input_check_accepts_and_refuses_what_the_checks_one_by_one_do(param_form, path, monkeypatch):
    # B = 1: the check of few rows (float64: compiled, filters/_few_rows.py; other dtypes numpy); "torch": the
    # batched torch check that larger batches take
    if path == "torch":
        monkeypatch.setattr(gaussian, "_NUMPY_CHECK_MAX_ROWS", 0)
    model = DoubleIntegrator1D(param_form=param_form)
    ekf = EKF(model)
    lo = float(model.param_lower[0])
    base_mean = torch.tensor([[0.5, -1.0, lo + 0.5 if param_form == "mass" else 0.5]], dtype=f64)
    base_cov = torch.tensor([[[1.0, 0.2, 0.1], [0.2, 2.0, 0.0], [0.1, 0.0, 0.5]]], dtype=f64)

    def case(mean_edit=None, cov_edit=None, u_val=0.0):
        mean, cov = base_mean.clone(), base_cov.clone()
        if mean_edit:
            mean_edit(mean)
        if cov_edit:
            cov_edit(cov)
        return mean, cov, torch.full((1, 1), u_val, dtype=f64)

    def at(m, v):
        m[0, 2] = v

    def entry(i, j, v):
        def edit(c):
            c[0, i, j] = v
        return edit

    cases = [case(),
             case(cov_edit=entry(0, 1, 0.2 + 5e-10)), case(cov_edit=entry(0, 1, 0.2 + 5e-9)),  # asymmetry
             case(cov_edit=lambda c: c.copy_(torch.diag(torch.tensor([1.0, 0.0, 0.5], dtype=f64)))),  # singular
             case(cov_edit=lambda c: c.copy_(torch.diag(torch.tensor([1.0, -1e-10, 0.5], dtype=f64)))),
             case(cov_edit=lambda c: c.copy_(torch.diag(torch.tensor([1.0, -1e-8, 0.5], dtype=f64)))),
             case(cov_edit=entry(1, 1, math.inf)), case(cov_edit=entry(2, 0, math.nan)),
             case(mean_edit=lambda m: m[:, :2].fill_(1e308)),  # the sum overflows: a false alarm, accepted
             case(mean_edit=lambda m: at(m, lo - 1e-13)), case(mean_edit=lambda m: at(m, lo - 1e-11)),
             case(u_val=math.nan), case(u_val=1e308)]
    if param_form == "inverse":
        hi = float(model.param_upper[0])
        cases += [case(mean_edit=lambda m: at(m, hi + 1e-13)), case(mean_edit=lambda m: at(m, hi + 1e-11))]
    outcomes = []
    for mean, cov, uu in cases:
        want = _old_check_raises(ekf, mean, cov, uu)
        try:
            ekf._inputs(Belief(mean, cov), uu)
            got = False
        except ValueError:
            got = True
        outcomes.append((got, want))
    assert all(g == w for g, w in outcomes), outcomes
    # the fast verdicts themselves (before _explain rescues a false alarm) are the same on both paths, but for
    # case 8: the torch check sums a row's entries (1e308 + 1e308 overflows: a false alarm), numpy tests each
    fast = [ekf._values_ok(mean, cov, uu, None) for mean, cov, uu in cases]
    monkeypatch.setattr(gaussian, "_NUMPY_CHECK_MAX_ROWS", 0 if path == "numpy" else 8)
    other = [ekf._values_ok(mean, cov, uu, None) for mean, cov, uu in cases]
    numpy_v, torch_v = (fast, other) if path == "numpy" else (other, fast)
    # a few float64 rows check in a compiled loop (filters/_few_rows.py): the numpy check's verdicts
    assert numpy_v == [ekf._values_ok_numpy(mean, cov, uu, None) for mean, cov, uu in cases]
    assert numpy_v[8] is True and torch_v[8] is False
    assert numpy_v[:8] + numpy_v[9:] == torch_v[:8] + torch_v[9:]
    assert [w for _, w in outcomes[:12]] == [False, False, True, False, False, True, True, True, False, False, True,
                                             True]


@pytest.mark.parametrize("param_form", ["mass", "inverse"])
def test_gradients_through_the_closed_form_equal_autograd(param_form, gen):
    # The EKF step differentiated with respect to the belief and the action: the closed form's own
    # derivatives (F depends on the state) against autograd's double backward.
    hook = EKF(DoubleIntegrator1D(param_form=param_form, measurement_noise_std=0.1))
    auto = EKF(_NoHook(param_form=param_form, measurement_noise_std=0.1))
    b, u, o = _inputs(hook.model, 5, gen)
    grads = []
    for f in (hook, auto):
        mean, uu = b.mean.clone().requires_grad_(), u.clone().requires_grad_()
        nb = f.step(Belief(mean, b.cov), uu, o)
        (nb.mean.sum() + nb.cov.sum()).backward()
        grads.append((mean.grad, uu.grad))
    _close(grads[0][0], grads[1][0], 1e-10)
    _close(grads[0][1], grads[1][1], 1e-10)


def _wide_rows(model, batch, gen):
    """Beliefs, actions: the first half of the rows far wider in the parameter, so that some rows' sigma points
    cross a bound (clamped) and others' do not."""
    b, u, _ = _inputs(model, batch, gen, spread=0.4)
    cov = b.cov.clone()
    cov[:batch // 2, 2, 2] = cov[:batch // 2, 2, 2] * 400.0
    return b.mean, cov, u


@pytest.mark.parametrize("param_form", ["mass", "inverse"])
def test_ukf_few_row_clamp_test_agrees_with_the_batched_one(param_form, gen):
    # few rows (<= 8) test, clamp and restore the sigma points' parameters in numpy (one row: its action broadcast
    # to the points), more rows in torch; a NaN row is clamped in both
    model = DoubleIntegrator1D(param_form=param_form)
    ukf = UKF(model)
    mean, cov, u = _wide_rows(model, 24, gen)
    many = ukf._predict(mean, cov, u)
    for k in (1, 3):
        few = [ukf._predict(mean[i:i + k], cov[i:i + k], u[i:i + k]) for i in range(0, 24, k)]
        _close(torch.cat([f[0] for f in few]), many[0], 1e-13)
        _close(torch.cat([f[1] for f in few]), many[1], 1e-13)
    bad = mean[:2].clone()
    bad[0, 2] = math.nan
    for nm, nc in (ukf._predict(bad, cov[:2], u[:2]), [t[:2] for t in ukf._predict(
            torch.cat([bad, mean[2:]]), cov, u)]):
        assert torch.isnan(nm[0]).any() and torch.isfinite(nm[1]).all()


class _GainedIntegrator(DoubleIntegrator1D):
    """The 1D model with its force scaled by a parameter tensor (a model tensor that can require grad)."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.gain = torch.nn.Parameter(torch.tensor(1.3, dtype=f64))

    def dynamics(self, s, u):
        return super().dynamics(s, self.gain * u)


@pytest.mark.parametrize("param_form", ["mass", "inverse"])
def test_ukf_few_row_predict_keeps_a_model_tensors_graph(param_form, gen):
    # a model tensor requiring grad (not the belief): the few-row path clamps in numpy and keeps the graph
    # through the dynamics, with the batched path's gradient
    model = _GainedIntegrator(param_form=param_form)
    ukf = UKF(model)
    mean, cov, u = _wide_rows(model, 10, gen)
    grads = []
    for rows in ([slice(i, i + 1) for i in range(10)], [slice(0, 10)]):
        model.gain.grad = None
        total = sum(sum(t.sum() for t in ukf._predict(mean[r], cov[r], u[r])) for r in rows)
        total.backward()
        grads.append(model.gain.grad.clone())
    _close(grads[0], grads[1], 1e-10)
    assert float(grads[0]) != 0.0


# ----- a few rows: the compiled loops of filters/_few_rows.py against the torch path ---------------------------
def _few_model(name):
    from helpers import make_spring
    from torchbamdp.examples.pendulum import Pendulum
    from torchbamdp.models import PlanarManipulation
    return {"1d-mass": lambda: DoubleIntegrator1D(param_form="mass"),
            "1d-inverse": lambda: DoubleIntegrator1D(param_form="inverse"),
            "planar": lambda: PlanarManipulation(measurement_noise_std=0.05),
            "pendulum": Pendulum, "spring": make_spring}[name]()


def _few_rows_inputs(model, batch, gen):
    """Beliefs near the parameters' lower bounds, wide in the first rows (sigma points cross the bounds), actions,
    and observations far from the predicted ones (updates leave the bounds: the projection and clamp run)."""
    s = model.s_dim
    a = torch.randn(batch, s, s, generator=gen, dtype=f64) * 0.3
    cov = a @ a.transpose(1, 2) + 0.02 * torch.eye(s, dtype=f64)
    lo, hi = model.param_lower, model.param_upper
    mid = torch.where(torch.isfinite(lo), lo, torch.zeros_like(lo))
    mid = torch.where(torch.isfinite(hi), torch.minimum(mid + 0.1, 0.5 * (mid + hi)), mid + 0.1)
    mean = torch.randn(batch, s, generator=gen, dtype=f64)
    mean[:, model.x_dim:] = mid + 0.05 * torch.rand(batch, model.p_dim, generator=gen, dtype=f64)
    cov[:max(1, batch // 2), model.x_dim:, model.x_dim:] *= 25.0
    u = 3 * torch.randn(batch, model.u_dim, generator=gen, dtype=f64)
    o = 5 * torch.randn(batch, model.z_dim, generator=gen, dtype=f64)
    return mean, cov, u, o


def _count_kernel_calls(monkeypatch):
    from torchbamdp.filters import _few_rows
    calls = []
    for name in _few_rows.__all__:
        fn = getattr(_few_rows, name)
        monkeypatch.setattr(_few_rows, name, lambda *a, _fn=fn, _n=name: (calls.append(_n), _fn(*a))[1])
    return calls


def _run_all(f, mean, cov, u, o):
    """Every result of the filter's predict, update and public step on (mean, cov, u, o), as one list."""
    pm, pc = f._predict(mean, cov, u)
    um, uc, inn = f._update(pm, pc, u, o, innovation=True)
    sb, sinn = f.step_with_innovation(Belief(mean, cov), u, o)
    return [pm, pc, um, uc, inn.residual, inn.cov, inn.log_likelihood, inn.nis, sb.mean, sb.cov, sinn.nis]


@pytest.mark.parametrize("bound_mode", ["project", "clamp", "none"])
@pytest.mark.parametrize("model_name", ["1d-mass", "1d-inverse", "planar", "pendulum", "spring"])
@pytest.mark.parametrize("name", ["ekf", "iekf", "ukf"])
def test_few_row_kernels_equal_the_torch_path(name, model_name, bound_mode, gen, monkeypatch):
    # at most FEW_ROWS float64 CPU rows without a graph: the arithmetic in numba loops, the same formulas as the
    # torch path (FEW_ROWS = 0) to rounding; 1 and 3 rows, bounds crossed by sigma points and by updates
    model = _few_model(model_name)
    f = make_filter(name, model, bound_mode=bound_mode)
    mean, cov, u, o = _few_rows_inputs(model, 3, gen)
    if bound_mode == "none" or name == "ukf":  # a belief outside the bounds is only accepted without them
        mean = mean.clone()
    calls = _count_kernel_calls(monkeypatch)
    for rows in (slice(0, 1), slice(0, 3)):
        args = (mean[rows], cov[rows], u[rows], o[rows])
        monkeypatch.setattr(gaussian, "FEW_ROWS", 0)
        n = len(calls)
        want = _run_all(f, *args)
        assert len(calls) == n
        monkeypatch.setattr(gaussian, "FEW_ROWS", 8)
        got = _run_all(f, *args)
        for g_, w_ in zip(got, want):
            scale = float(w_.abs().nan_to_num(0.0).amax()) if w_.numel() else 1.0
            torch.testing.assert_close(g_, w_, rtol=1e-9, atol=1e-12 * max(scale, 1.0), equal_nan=True)
    assert "values_ok" in calls  # the public step's input check
    linear_h = model.constant_observation_jacobian
    if name == "ukf":
        assert "ukf_points" in calls and "ukf_moments" in calls and "kalman_ukf" in calls
        assert ("gather_selected" if linear_h else "ukf_obs_moments") in calls
    else:
        assert "ekf_predict" in calls
        assert ("kalman_joseph" in calls) == linear_h  # a Jacobian-free observation update stays in torch


def test_few_row_kernels_move_bounded_estimates_as_the_torch_path_does(gen, monkeypatch):
    # the inputs above do leave the bounds: the torch path projects some row, and the kernels agree with it
    model = DoubleIntegrator1D(param_form="mass")
    lo = float(model.param_lower[0])
    for name in ("ekf", "ukf"):
        f = make_filter(name, model)
        mean, cov, u, o = _few_rows_inputs(model, 6, gen)
        o[:, 0] = o[:, 0] + 200.0 * u[:, 0].sign()  # a large velocity: a small mass
        outs = []
        for rows in (0, 8):
            monkeypatch.setattr(gaussian, "FEW_ROWS", rows)
            outs.append(f.step(Belief(mean, cov), u, o))
        assert bool((outs[0].mean[:, 2] == lo).any())
        _close(outs[1].mean, outs[0].mean, 1e-10)
        _close(outs[1].cov, outs[0].cov, 1e-10)


def _same_bits(got, want):
    for g_, w_ in zip(got, want):
        assert torch.equal(g_.isnan(), w_.isnan()) and torch.equal(g_.nan_to_num(7.0), w_.nan_to_num(7.0))


def test_few_row_kernels_hand_back_what_the_torch_path_decides(gen, monkeypatch):
    # a covariance without a Cholesky factor (a state known exactly): the UKF's points need the torch path's
    # jitter; an S that does not factor (R = 0 and no uncertainty in what is observed): the EKF's LU gain; a value
    # that is not finite (a NaN or infinite entry, an overflow): the torch path's NaN / infinity pattern. Each call
    # goes back to the torch path whole, so the results are its bits
    model = DoubleIntegrator1D(param_form="inverse", measurement_noise_std=0.0)
    mean, cov, u, o = _few_rows_inputs(model, 3, gen)
    singular = cov.clone()
    singular[1, :2, :] = 0.0
    singular[1, :, :2] = 0.0
    nan_mean = mean.clone()
    nan_mean[0, 2] = math.nan
    inf_cov = cov.clone()
    inf_cov[2, 2, 2] = math.inf
    big_u = u * 1e200  # F P F^T (and the points' spread) overflow
    cases = [("ukf", lambda f: f._predict(mean, singular, u)),
             ("ekf", lambda f: f._update(mean, singular, u, o, innovation=True)[:2])]
    for name in ("ekf", "iekf", "ukf"):
        cases += [(name, lambda f: f._predict(nan_mean, cov, u)), (name, lambda f: f._predict(mean, inf_cov, u)),
                  (name, lambda f: f._predict(mean, cov, big_u)),
                  (name, lambda f: f._update(nan_mean, cov, u, o)[:2]), (name, lambda f: f._update(mean, inf_cov, u, o)[:2])]
    calls = _count_kernel_calls(monkeypatch)
    for k, (name, fn) in enumerate(cases):
        f = make_filter(name, model, min_measurement_var=0.0)
        monkeypatch.setattr(gaussian, "FEW_ROWS", 0)
        want = fn(f)
        monkeypatch.setattr(gaussian, "FEW_ROWS", 8)
        n = len(calls)
        got = fn(f)
        assert len(calls) > n  # the kernels ran and handed back
        _same_bits(got, want)
        assert k < 2 or not all(bool(torch.isfinite(w_).all()) for w_ in want)  # the non-finite cases are so


def test_few_row_kernels_follow_model_and_config_changes(gen, monkeypatch):
    # the kernels' constants are cached with the noise tuple (model.cache_key()) and the config: a parameter
    # bound made finite in place (planar r_x, unbounded at construction: clamped, not projected, as apply_bounds
    # does) and a config replaced on the filter reach them
    import dataclasses
    from torchbamdp.models import PlanarManipulation
    m = PlanarManipulation(measurement_noise_std=0.05)
    f = UKF(m)
    mean = torch.zeros(1, m.s_dim, dtype=f64)
    mean[0, 6:9] = 2.0
    mean[0, 9] = -1.0
    cov = 0.01 * torch.eye(m.s_dim, dtype=f64)[None]
    u, o = torch.zeros(1, m.u_dim, dtype=f64), torch.zeros(1, m.z_dim, dtype=f64)
    f._update(mean, cov, u, o)
    with torch.no_grad():
        m.param_lower[3] = 0.0
    outs = []
    for rows in (0, 8):
        monkeypatch.setattr(gaussian, "FEW_ROWS", rows)
        outs.append(f._update(mean, cov, u, o)[:2])
    assert float(outs[0][0][0, 9]) == 0.0
    _close(outs[1][0], outs[0][0], 1e-10)
    _close(outs[1][1], outs[0][1], 1e-10)
    model = DoubleIntegrator1D(param_form="mass", measurement_noise_std=0.05)
    ekf = EKF(model)
    mean = torch.tensor([[0.0, 0.0, 1.05]], dtype=f64)
    cov = torch.diag(torch.tensor([0.1, 0.1, 0.5], dtype=f64))[None].clone()
    cov[0, 1, 2] = cov[0, 2, 1] = 0.2
    u, o = torch.ones(1, 1, dtype=f64), torch.tensor([[0.0, -3.0]], dtype=f64)
    ekf._update(mean, cov, u, o)
    ekf.config = dataclasses.replace(ekf.config, bound_mode="none")
    outs = []
    for rows in (0, 8):
        monkeypatch.setattr(gaussian, "FEW_ROWS", rows)
        outs.append(ekf._update(mean, cov, u, o)[0])
    assert bool((outs[0][:, 2] < float(model.param_lower[0])).any())  # no bound: left below it
    _close(outs[1], outs[0], 1e-10)


def test_few_row_kernels_serve_a_model_tensor_that_requires_grad_under_no_grad(gen, monkeypatch):
    # no graph to keep (grad disabled) although a model tensor requires grad: the kernels run on detached
    # values; with grad enabled the torch path keeps the graph
    class _Gained(_GainedIntegrator):  # the closed-form Jacobian would not see the gain
        def dynamics_and_jacobian(self, s, u):
            return None

    model = _Gained(param_form="inverse")
    mean, cov, u, o = _few_rows_inputs(model, 2, gen)
    calls = _count_kernel_calls(monkeypatch)
    for name in ("ekf", "ukf"):
        f = make_filter(name, model)
        with torch.no_grad():
            monkeypatch.setattr(gaussian, "FEW_ROWS", 0)
            want = f.step(Belief(mean, cov), u, o)
            monkeypatch.setattr(gaussian, "FEW_ROWS", 8)
            got = f.step(Belief(mean, cov), u, o)
        _close(got.mean, want.mean, 1e-10)
        _close(got.cov, want.cov, 1e-10)
        n = len(calls)
        assert n > 0
        f.step(Belief(mean, cov), u, o).mean.sum().backward()
        assert model.gain.grad is not None and {c for c in calls[n:]} <= {"values_ok"}
        model.gain.grad = None
