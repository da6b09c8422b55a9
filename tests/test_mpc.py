"""Certainty-equivalent MPC: checked against independent LP/QP formulations written here with scipy."""

import math

import numpy as np
import pytest
import torch
from scipy.optimize import linprog, lsq_linear

import torchbamdp
from torchbamdp import Belief
from torchbamdp.models import DoubleIntegrator1D, PlanarManipulation
from torchbamdp.planners.base import Planner
from torchbamdp.planners.mpc import MPC, MPCConfig

pytest.importorskip("cvxpy")

H = 20


def di_matrices(m, dt=0.1):
    """The 1D model's exact linear dynamics at mass m (paper b-form), state (v, p)."""
    a = dt / m
    return np.array([[1.0, 0.0], [dt, 1.0]]), np.array([a, a * a])


def belief_1d(rows):
    """rows of (v, p, m) -> Belief with the scenario's covariance."""
    mean = torch.tensor(rows, dtype=torch.float64)
    return Belief(mean, torch.diag_embed(torch.tensor([0.0, 0.0, 10.0], dtype=torch.float64).expand(len(rows), -1)).clone())


def lp_reference(x0, m, horizon=H, umax=300.0, wx=(3.0, 10.0), wu=1.0):
    """min sum_{t=1..H} wx.|x_t| + sum_{t=0..H-1} wu |u_t|, with explicit slacks; linprog (HiGHS).

    Variable vector: [u (H), x (H+1, 2), sx (H, 2), su (H)].
    """
    A, Bv = di_matrices(m)
    nu, nx = horizon, 2 * (horizon + 1)
    n = nu + nx + 2 * horizon + horizon
    iu = lambda t: t  # noqa: E731
    ix = lambda t, i: nu + 2 * t + i  # noqa: E731
    isx = lambda t, i: nu + nx + 2 * (t - 1) + i  # noqa: E731  (t = 1..H)
    isu = lambda t: nu + nx + 2 * horizon + t  # noqa: E731
    cost = np.zeros(n)
    for t in range(1, horizon + 1):
        cost[isx(t, 0)], cost[isx(t, 1)] = wx
    for t in range(horizon):
        cost[isu(t)] = wu
    Aeq, beq = [], []
    for i in range(2):
        row = np.zeros(n)
        row[ix(0, i)] = 1.0
        Aeq.append(row)
        beq.append(x0[i])
    for t in range(horizon):
        for i in range(2):
            row = np.zeros(n)
            row[ix(t + 1, i)] = 1.0
            for j in range(2):
                row[ix(t, j)] -= A[i, j]
            row[iu(t)] -= Bv[i]
            Aeq.append(row)
            beq.append(0.0)
    Aub, bub = [], []
    for t in range(1, horizon + 1):
        for i in range(2):
            for sgn in (1.0, -1.0):  # sgn * x - s <= 0
                row = np.zeros(n)
                row[ix(t, i)] = sgn
                row[isx(t, i)] = -1.0
                Aub.append(row)
                bub.append(0.0)
    for t in range(horizon):
        for sgn in (1.0, -1.0):
            row = np.zeros(n)
            row[iu(t)] = sgn
            row[isu(t)] = -1.0
            Aub.append(row)
            bub.append(0.0)
    bounds = [(-umax, umax)] * nu + [(None, None)] * nx + [(0, None)] * (3 * horizon)
    res = linprog(cost, A_ub=np.array(Aub), b_ub=np.array(bub), A_eq=np.array(Aeq), b_eq=np.array(beq),
                  bounds=bounds, method="highs")
    assert res.status == 0
    return res.x[0], -res.fun, res.x[:nu]


def qp_reference(x0, m, horizon=H, umax=300.0, wx=(3.0, 10.0), wu=1.0, tie=0.0):
    """The L2 problem condensed to a bounded least-squares problem over u, solved by scipy's lsq_linear."""
    A, Bv = di_matrices(m)
    # x_t = A^t x0 + sum_{k<t} A^{t-1-k} B u_k, t = 1..H
    Phi = np.zeros((2 * horizon, 2))
    Gam = np.zeros((2 * horizon, horizon))
    At = np.eye(2)
    for t in range(1, horizon + 1):
        At = A @ At
        Phi[2 * (t - 1): 2 * t] = At
        for k in range(t):
            Gam[2 * (t - 1): 2 * t, k] = np.linalg.matrix_power(A, t - 1 - k) @ Bv
    sq = np.sqrt(np.tile(np.array(wx), horizon))
    ru = math.sqrt(wu + tie * wu / umax)
    M = np.vstack([sq[:, None] * Gam, ru * np.eye(horizon)])
    rhs = np.concatenate([-sq * (Phi @ x0), np.zeros(horizon)])
    res = lsq_linear(M, rhs, bounds=(-umax, umax), method="bvls", tol=1e-12)
    u = res.x
    xs = Phi @ x0 + Gam @ u
    reward = -(np.tile(np.array(wx), horizon) * xs ** 2).sum() - wu * (u ** 2).sum()
    return u[0], reward, u


def test_protocol_and_config_dict():
    mpc = MPC(DoubleIntegrator1D())
    assert isinstance(mpc, Planner)
    d = mpc.config_dict()
    assert d["horizon"] == 20 and d["resolved_solver"] in ("CLARABEL", "HIGHS") and d["reward"] == "l1"


@pytest.mark.parametrize("state", [(0.0, 10.0, 5.0), (2.0, -3.0, 1.5), (-1.0, 0.4, 8.0)])
def test_l1_matches_linprog(state):
    v, p, m = state
    u0_ref, val_ref, _ = lp_reference(np.array([v, p]), m)
    b = belief_1d([state])
    # pure LP through HiGHS: the objective must agree tightly
    lp = MPC(DoubleIntegrator1D(), MPCConfig(tie_breaker=0.0, solver="HIGHS")).plan(b)
    assert lp.info["status"] == ["optimal"] and not bool(lp.info["fallback"][0])
    assert lp.value[0].item() == pytest.approx(val_ref, rel=1e-6)
    # default (tie breaker, auto solver): objective within the tie breaker's size, first action unique here
    res = MPC(DoubleIntegrator1D()).plan(b)
    assert res.value[0].item() == pytest.approx(val_ref, rel=1e-5)
    assert res.action.shape == (1, 1) and res.action.dtype == torch.float64
    assert res.action[0, 0].item() == pytest.approx(u0_ref, rel=1e-3, abs=1e-3)
    assert lp.action[0, 0].item() == pytest.approx(u0_ref, rel=1e-3, abs=1e-3)


def test_l1_default_scenario_batch():
    sc = torchbamdp.default_scenario("double-integrator")
    mass_sc = sc.replace(model_options={**dict(sc.model_options), "param_form": "mass"})
    b = mass_sc.initial_belief(3)
    res = MPC(mass_sc.make_model()).plan(b)
    u0_ref, val_ref, _ = lp_reference(np.array([0.0, 10.0]), 5.0)
    assert torch.allclose(res.action[:, 0], torch.full((3,), u0_ref, dtype=torch.float64), rtol=1e-3)
    # the default filters 1/m: certainty equivalence then plans with the mass 1 / E[1/m]
    bi = sc.initial_belief(3)
    inv = MPC(sc.make_model()).plan(bi)
    u0_inv, _, _ = lp_reference(np.array([0.0, 10.0]), 1.0 / float(bi.mean[0, 2]))
    assert torch.allclose(inv.action[:, 0], torch.full((3,), u0_inv, dtype=torch.float64), rtol=1e-3)
    assert res.info["objective"].dtype == torch.float64 and res.info["solve_time_s"].shape == (3,)
    assert isinstance(res.info["plan_time_s"], float) and len(res.info["status"]) == 3
    assert not bool(res.info["fallback"].any())


@pytest.mark.parametrize("state", [(0.0, 0.05, 5.0), (0.3, -0.2, 2.0), (0.0, 10.0, 5.0), (0.0, 400.0, 5.0)])
@pytest.mark.parametrize("solver", [None, "HIGHS"])
def test_l2_matches_bounded_least_squares(state, solver):
    v, p, m = state
    tie = 1e-6
    u0_ref, val_ref, u_ref = qp_reference(np.array([v, p]), m, tie=tie)
    res = MPC(DoubleIntegrator1D(reward="l2"), MPCConfig(solver=solver, tie_breaker=tie)).plan(belief_1d([state]))
    assert res.info["status"] == ["optimal"]
    assert res.action[0, 0].item() == pytest.approx(u0_ref, rel=1e-4, abs=1e-5)
    assert res.value[0].item() == pytest.approx(val_ref, rel=1e-6, abs=1e-9)
    if state[1] == 400.0:
        assert abs(u_ref[0]) == pytest.approx(300.0)  # this case has the bound active


def test_l2_unconstrained_linear_system():
    """Bounds inactive: u* solves the normal equations (G' Q G + R) u = -G' Q Phi x0."""
    x0, m = np.array([0.1, 0.2]), 3.0
    A, Bv = di_matrices(m)
    Phi = np.vstack([np.linalg.matrix_power(A, t) for t in range(1, H + 1)])
    Gam = np.zeros((2 * H, H))
    for t in range(1, H + 1):
        for k in range(t):
            Gam[2 * (t - 1): 2 * t, k] = np.linalg.matrix_power(A, t - 1 - k) @ Bv
    Q = np.diag(np.tile([3.0, 10.0], H))
    u = np.linalg.solve(Gam.T @ Q @ Gam + np.eye(H), -Gam.T @ Q @ Phi @ x0)
    assert np.abs(u).max() < 300
    res = MPC(DoubleIntegrator1D(reward="l2"), MPCConfig(tie_breaker=0.0)).plan(belief_1d([(0.1, 0.2, m)]))
    assert res.action[0, 0].item() == pytest.approx(u[0], rel=1e-5, abs=1e-6)


def test_linearisation_1d_exact():
    mpc = MPC(DoubleIntegrator1D())
    mean = torch.tensor([[1.0, 2.0, 4.0]], dtype=torch.float64)
    A, Bm, c = mpc.linearize(mean)
    A_ref, B_ref = di_matrices(4.0)
    assert np.allclose(A[0].numpy(), A_ref) and np.allclose(Bm[0, :, 0].numpy(), B_ref)
    assert torch.allclose(c, torch.zeros_like(c), atol=1e-12)


def test_planar_smoke():
    model = PlanarManipulation()
    b = torchbamdp.default_scenario("planar-manipulation").initial_belief(2)
    mean = b.mean.clone()
    mean[1, :3] = torch.tensor([-2.0, 3.0, -0.5], dtype=torch.float64)
    b = Belief(mean, b.cov)
    res = MPC(model, MPCConfig(horizon=20)).plan(b)
    assert res.action.shape == (2, 3) and torch.isfinite(res.action).all()
    assert bool((res.action.abs() <= model.u_max + 1e-9).all())
    assert not bool(res.info["fallback"].any()) and torch.isfinite(res.value).all()
    # the plan's linearisation reproduces the model at the mean for u = 0 and is first-order in u
    mpc = MPC(model)
    A, Bm, c = mpc.linearize(b.mean)
    u = torch.tensor([[1e-3, -2e-3, 1e-3]] * 2, dtype=torch.float64)
    exact = model.dynamics(b.mean, u)[:, :6]
    lin = (A @ b.mean[:, :6, None]).squeeze(-1) + (Bm @ u[:, :, None]).squeeze(-1) + c
    assert torch.allclose(lin, exact, atol=1e-8)


def test_failure_uses_fallback(monkeypatch):
    model = DoubleIntegrator1D()
    mpc = MPC(model)
    b = belief_1d([(0.0, 10.0, 5.0), (0.0, -0.1, 5.0)])
    mpc.plan(b)  # build

    def boom(*a, **k):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(mpc._problem, "solve", boom)
    res = mpc.plan(b)
    assert bool(res.info["fallback"].all())
    assert torch.allclose(res.action, torch.tensor([[-40.0], [0.4]], dtype=torch.float64))
    assert all(s.startswith("error: RuntimeError") for s in res.info["status"])
    assert torch.isnan(res.value).all() and torch.isnan(res.info["objective"]).all()

    # status not optimal
    monkeypatch.setattr(mpc._problem, "solve", lambda *a, **k: None)
    monkeypatch.setattr(type(mpc._problem), "status", property(lambda self: "infeasible"))
    res = mpc.plan(b)
    assert bool(res.info["fallback"].all()) and res.info["status"] == ["infeasible", "infeasible"]


def test_nan_parameter_falls_back_and_zero_mode():
    b = belief_1d([(0.0, 100.0, float("nan")), (0.0, 10.0, 5.0)])
    res = MPC(DoubleIntegrator1D()).plan(b)
    assert res.info["fallback"].tolist() == [True, False]
    assert res.info["status"][0] == "nonfinite_linearisation"
    assert res.action[0, 0].item() == -300.0  # clip(-4 * 100)
    assert torch.isfinite(res.action).all()
    res0 = MPC(DoubleIntegrator1D(), MPCConfig(fallback="zero")).plan(b)
    assert res0.action[0, 0].item() == 0.0
    # a NaN position: the fallback is still finite
    resn = MPC(DoubleIntegrator1D()).plan(belief_1d([(0.0, float("nan"), 5.0)]))
    assert bool(resn.info["fallback"][0]) and torch.isfinite(resn.action).all()


@pytest.mark.parametrize("field,value", [("horizon", 0), ("horizon", 2.5), ("tie_breaker", -1e-3),
                                         ("tie_breaker", float("nan")), ("fallback", "pid"),
                                         ("solver", "NOT_A_SOLVER"), ("fallback_gain", -1.0)])
def test_config_validation(field, value):
    with pytest.raises(ValueError, match=field):
        MPCConfig(**{field: value})


def test_rejects_osqp_for_l1_and_bad_belief():
    with pytest.raises(ValueError, match="solver"):
        MPC(DoubleIntegrator1D(), MPCConfig(solver="osqp"))
    assert MPC(DoubleIntegrator1D(reward="l2"), MPCConfig(solver="osqp")).solver == "OSQP"
    mpc = MPC(DoubleIntegrator1D())
    with pytest.raises(ValueError, match="belief"):
        mpc.plan(torch.zeros(1, 3))
    with pytest.raises(ValueError, match="belief"):
        mpc.plan(torchbamdp.default_scenario("planar-manipulation").initial_belief(1))


def test_deterministic_and_rows_independent():
    rows = [(0.0, 10.0, 5.0), (1.0, -4.0, 2.0), (-0.5, 0.3, 9.0), (0.0, 10.0, 1.0)]
    b = belief_1d(rows)
    for reward in ("l1", "l2"):
        mpc = MPC(DoubleIntegrator1D(reward=reward))
        r1 = mpc.plan(b)
        r2 = mpc.plan(b)
        assert torch.equal(r1.action, r2.action)
        for j in range(len(rows)):
            rj = mpc.plan(b[j], row_ids=torch.tensor([j]))
            assert torch.allclose(rj.action[0], r1.action[j], rtol=1e-9, atol=1e-9)
        # a fresh instance gives the same answer
        r3 = MPC(DoubleIntegrator1D(reward=reward)).plan(b)
        assert torch.allclose(r3.action, r1.action, rtol=1e-9, atol=1e-9)
