import math

import pytest
import torch

import torchbamdp as tb
from torchbamdp import Belief, BeliefMDP, RowRNG
from torchbamdp.models import DoubleIntegrator1D, PlanarManipulation
from helpers import make_spring

f64 = torch.float64


def test_same_seed_same_result_and_rows_independent_of_batch():
    sc = tb.default_scenario("planar-manipulation")
    model = sc.make_model()
    G = BeliefMDP(model)
    b = sc.initial_belief(30)
    u = torch.linspace(-50, 50, 90, dtype=f64).view(30, 3)
    b1, r1 = G.generate(b, u, generator=torch.Generator().manual_seed(7))
    b2, r2 = G.generate(b, u, generator=torch.Generator().manual_seed(7))
    assert torch.equal(b1.mean, b2.mean) and torch.equal(b1.cov, b2.cov) and torch.equal(r1, r2)
    b3, _ = G.generate(b, u, generator=torch.Generator().manual_seed(8))
    assert not torch.equal(b1.mean, b3.mean)
    j = 11
    rng = RowRNG.from_generator(torch.Generator().manual_seed(7), 1, row_ids=torch.tensor([j]))
    bj, rj = G.generate(b[j], u[j:j + 1], generator=rng)
    torch.testing.assert_close(bj.mean, b1.mean[j:j + 1], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(rj, r1[j:j + 1])


def test_reward_is_the_reward_of_the_current_mean():
    model = DoubleIntegrator1D()
    b = tb.default_scenario().initial_belief(5)
    u = torch.full((5, 1), 20.0, dtype=f64)
    _, r = BeliefMDP(model).generate(b, u, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(r, model.reward(b.mean, u))


def test_observation_is_random_and_the_filter_is_unbiased():
    # Linear model, known parameter: E[mean(b')] = A mean + B u and the spread of mean(b') equals
    # the variance the Kalman update removes, K S K^T.
    model = make_spring(param_drift_std=0.0)
    G = BeliefMDP(model)
    n = 20000
    cov = torch.zeros(n, 3, 3, dtype=f64)
    cov[:, :2, :2] = torch.tensor([[0.2, 0.0], [0.0, 0.1]], dtype=f64)
    b = Belief(torch.tensor([1.0, 0.0, 4.0], dtype=f64).expand(n, 3).clone(), cov)
    u = torch.ones(n, 1, dtype=f64)
    nb, _ = G.generate(b, u, generator=torch.Generator().manual_seed(3))
    pred = G.filter.predict(b[0], u[:1])
    spread = nb.mean[:, :2].var(0)
    removed = torch.diagonal(pred.cov[0, :2, :2] - nb.cov[0, :2, :2])
    assert torch.allclose(nb.mean[:, :2].mean(0), pred.mean[0, :2], atol=4 * float(spread.max().sqrt()) / n**0.5)
    torch.testing.assert_close(spread, removed, rtol=0.05, atol=0)


def test_sampled_parameters_are_held_at_the_bound():
    model = DoubleIntegrator1D()
    G = BeliefMDP(model)
    n = 4000
    b = Belief(torch.tensor([0.0, 0.0, 1.2], dtype=f64).expand(n, 3).clone(),
               torch.diag(torch.tensor([0.0, 0.0, 4.0], dtype=f64)).expand(n, 3, 3).clone())
    rng = RowRNG.from_generator(torch.Generator().manual_seed(1), n)
    s, _ = G.sample_transition(b.mean, b.cov, torch.zeros(n, 1, dtype=f64), rng, (0,))
    assert float(s[:, 2].min()) >= 1.0 - 1e-5
    assert float((s[:, 2] < 1.0 + 5e-3).float().mean()) == pytest.approx(0.46, abs=0.03)  # P(N(1.2, 4) < 1)


def test_bad_action_shape():
    G = BeliefMDP(PlanarManipulation())
    b = tb.default_scenario("planar-manipulation").initial_belief(2)
    with pytest.raises(ValueError, match=r"action: expected shape \(2, 3\), got \(2, 1\)"):
        G.generate(b, torch.zeros(2, 1, dtype=f64), generator=torch.Generator())


def test_one_validity_rule_for_beliefs():
    from torchbamdp.belief import valid_moments, valid_rows
    from torchbamdp.shapes import valid_gaussian_rows

    eye = torch.eye(3, dtype=f64)
    good = eye.clone()
    nan_mean = eye.clone()
    asym = eye.clone()
    asym[0, 1] = 1e-3
    not_psd = torch.diag(torch.tensor([1.0, 1.0, -1e-6], dtype=f64))
    tiny_neg = torch.diag(torch.tensor([1.0, 1.0, -1e-12], dtype=f64))  # within the 1e-9 tolerance
    inf_cov = eye.clone()
    inf_cov[2, 2] = math.inf
    cov = torch.stack([good, nan_mean, asym, not_psd, tiny_neg, inf_cov, torch.zeros(3, 3, dtype=f64)])
    mean = torch.zeros(7, 3, dtype=f64)
    mean[1, 0] = math.nan
    expect = [True, False, False, False, True, False, True]
    assert valid_moments(mean, cov).tolist() == expect
    assert valid_rows(Belief(mean, cov)).tolist() == expect == Belief(mean, cov).valid_rows().tolist()
    assert valid_gaussian_rows(mean, cov).tolist() == expect  # the closed loop's name for the same rule


def test_a_row_whose_eigh_fails_gets_nan_not_an_exception(monkeypatch):
    # Fig. mass2D at prior mass std 31.6 crashed a whole reproduction: torch.linalg.eigh did not converge on one
    # ill-conditioned row of the batch. Simulated here: eigh raises for any matrix holding the marker value.
    import torchbamdp.belief_mdp as bm
    from torchbamdp.random import RowRNG
    from helpers import EIGH_FAIL_MARKER, fail_eigh_on_marker
    fail_eigh_on_marker(monkeypatch)
    cov = torch.eye(3, dtype=torch.float64).repeat(4, 1, 1)
    cov[1] = torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64))  # not PSD: clipped spectrum
    cov[2] = cov[1].clone()
    cov[2, 0, 0] = EIGH_FAIL_MARKER  # not PSD, and eigh "fails" on it
    cov[3, 0, 0] = float("inf")  # not finite
    mean = torch.zeros(4, 3, dtype=torch.float64)
    s = bm.sample_gaussian(mean, cov, RowRNG.from_generator(torch.Generator().manual_seed(0), 4), (1,))
    assert torch.isfinite(s[:2]).all() and torch.isnan(s[2]).all() and not torch.isfinite(s[3]).all()
    z = RowRNG.from_generator(torch.Generator().manual_seed(0), 4).normal((1,), 3, dtype=torch.float64)
    torch.testing.assert_close(s[0], z[0], rtol=1e-11, atol=1e-11)  # the identity factor (with its 1e-12 jitter)
    assert s[1, 1] == 0.0  # the negative direction clipped to 0
