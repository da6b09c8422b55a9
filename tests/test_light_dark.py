"""The light-dark benchmark (LightDark1D) and an uncertain initial state (Scenario.x0_std)."""

import math

import pytest
import torch

import torchbamdp as tb
from torchbamdp.experiments import make_planner
from torchbamdp.filters import EKF, value_and_jacobian
from torchbamdp.models import LightDark1D, check_model
from torchbamdp.random import RowRNG

f64 = torch.float64
PS = torch.tensor([-3.0, 0.0, 4.9, 5.0, 5.3, 10.0, 25.0], dtype=f64)  # positions around the light at 5


def _states(p: torch.Tensor, mass: float = 2.0) -> torch.Tensor:
    """(len(p), 3) states (v, p, m) with v = 0.7."""
    return torch.stack([torch.full_like(p, 0.7), p, torch.full_like(p, mass)], -1)


@pytest.mark.parametrize("form", ["mass", "inverse"])
@pytest.mark.parametrize("b_form", ["paper", "physical"])
def test_check_model_passes(form, b_form):
    check_model(LightDark1D(param_form=form, b_form=b_form))
    check_model(LightDark1D(param_form=form, b_form=b_form, reward="l2", measurement_noise_std=0.2,
                            light_position=-2.0, light_slope=2.0, light_floor=0.3))


def test_dynamics_are_the_double_integrators():
    s = _states(PS)
    u = torch.linspace(-300, 300, len(PS), dtype=f64).unsqueeze(1)
    for form in ("mass", "inverse"):
        ld, di = LightDark1D(param_form=form), tb.models.DoubleIntegrator1D(param_form=form)
        assert torch.equal(ld.dynamics(s, u), di.dynamics(s, u))
        assert ld.param_names == di.param_names and ld.observation_names == ("z",)
    assert not LightDark1D.constant_observation_jacobian


@pytest.mark.parametrize("sigma0, a, c, light", [(1.0, 0.5, 0.01, 5.0), (0.3, 2.0, 0.25, -1.0)])
def test_observation_jacobian_is_phi_prime_and_its_information_is_the_light_dark_sensors(sigma0, a, c, light):
    """H from autograd = d phi / dp (and 0 on v, m); phi'(p)^2 / sigma0^2 = 1 / (a (p - p_light)^2 + c)."""
    m = LightDark1D(measurement_noise_std=sigma0, light_slope=a, light_floor=c, light_position=light)
    s, u = _states(PS + light - 5.0), torch.zeros(len(PS), 1, dtype=f64)
    p = s[:, 1]
    z, H = value_and_jacobian(m.observe, s, u, 1)
    d = p - light
    torch.testing.assert_close(z[:, 0], sigma0 / math.sqrt(a) * torch.asinh(math.sqrt(a / c) * d),
                               rtol=1e-14, atol=1e-14)
    dphi = sigma0 / math.sqrt(a) * math.sqrt(a / c) / torch.sqrt(1 + (a / c) * d * d)
    torch.testing.assert_close(H[:, 0, 1], dphi, rtol=1e-13, atol=0.0)
    assert torch.equal(H[:, 0, 0], torch.zeros_like(p)) and torch.equal(H[:, 0, 2], torch.zeros_like(p))
    info = H[:, 0, 1] ** 2 / m.measurement_noise_cov()[0, 0]
    torch.testing.assert_close(info, 1 / (a * d * d + c), rtol=1e-13, atol=0.0)
    torch.testing.assert_close(info, m.sensor_std(p) ** -2, rtol=1e-13, atol=0.0)
    assert float(info[d == 0]) == pytest.approx(1 / c)  # best at the light, falling off on both sides


def test_one_ekf_update_shrinks_p_more_near_the_light():
    """Same prior, same reading of the mean: the posterior variance of p is 1 / (1 / P + 1 / sigma(p)^2)
    (the EKF's scalar update in p), far smaller at the light than at the start or at the goal."""
    m = LightDark1D(light_position=5.0)
    ekf = EKF(m)
    P = 4.0
    p = torch.tensor([5.0, 5.5, 0.0, 10.0], dtype=f64)
    mean = _states(p, 5.0)
    cov = torch.diag(torch.tensor([0.1, P, 1.0], dtype=f64)).expand(4, 3, 3).clone()
    u = torch.zeros(4, 1, dtype=f64)
    post = ekf.update(tb.Belief(mean, cov), u, m.observe(mean, u))
    var = post.cov[:, 1, 1]
    torch.testing.assert_close(var, 1 / (1 / P + m.sensor_std(p) ** -2), rtol=1e-10, atol=0.0)
    assert var[0] < var[1] < var[2] and var[2] == pytest.approx(float(var[3]))
    assert float(var[0]) < 0.011 and float(var[2]) > 3.0  # 0.01 at the light, ~3.0 at sigma(p) = 3.5
    torch.testing.assert_close(post.mean, mean)  # the reading of the mean moves nothing


def test_bad_sensor_settings_name_the_field():
    for kw, name in (({"measurement_noise_std": 0.0}, "measurement_noise_std"),
                     ({"light_slope": 0.0}, "light_slope"), ({"light_floor": -1.0}, "light_floor"),
                     ({"light_floor": math.inf}, "light_floor"), ({"light_position": math.nan}, "light_position")):
        with pytest.raises(ValueError, match=name):
            LightDark1D(**kw)
    with pytest.raises(ValueError, match="measurement_noise_std"):  # R = 0 given over the model's default
        tb.Scenario(model="light-dark", measurement_noise_std=0.0)
    assert tb.Scenario(model="light-dark") == tb.default_scenario("light-dark")  # its scenario_defaults


# ----- Scenario.x0_std ----------------------------------------------------------------------------------
def test_uncertain_initial_state_has_the_prior_moments():
    """B = 20000 true initial states: sample mean within 5 standard errors (std / sqrt(B)) of x0, sample std
    within 5 standard errors (~ std / sqrt(2 B)) of x0_std; a zero entry stays exactly at x0; the parameters
    are the draws without x0_std (their own tag)."""
    B = 20000
    sc = tb.default_scenario("light-dark").replace(x0_std=(0.5, 2.0))
    s = sc.sample_true_state(B, generator=torch.Generator().manual_seed(5))
    x0, std = torch.tensor(sc.x0, dtype=f64), torch.tensor(sc.x0_std, dtype=f64)
    assert ((s[:, :2].mean(0) - x0).abs() < 5 * std / math.sqrt(B)).all()
    assert ((s[:, :2].std(0) - std).abs() < 5 * std / math.sqrt(2 * B)).all()
    assert abs(float(torch.corrcoef(s[:, :2].T)[0, 1])) < 5 / math.sqrt(B)
    known = sc.replace(x0_std=None).sample_true_state(B, generator=torch.Generator().manual_seed(5))
    assert torch.equal(s[:, 2:], known[:, 2:])
    half = sc.replace(x0_std=(0.0, 2.0)).sample_true_state(B, generator=torch.Generator().manual_seed(5))
    assert torch.equal(half[:, 0], torch.zeros(B, dtype=f64)) and torch.equal(half[:, 1], s[:, 1])


def test_initial_belief_holds_the_state_prior():
    sc = tb.default_scenario("light-dark")
    b = sc.initial_belief(3)
    base = sc.replace(x0_std=None).initial_belief(3)
    assert torch.equal(b.cov[:, :2, :2], torch.diag(torch.tensor([0.0, 4.0], dtype=f64)).expand(3, 2, 2))
    assert torch.equal(b.mean, base.mean) and torch.equal(b.cov[:, 2:, :], base.cov[:, 2:, :])
    assert torch.equal(base.cov[:, :2, :2], torch.zeros(3, 2, 2, dtype=f64))
    assert sc.uncertain_x0 and not sc.replace(x0_std=(0.0, 0.0)).uncertain_x0


def test_uncertain_initial_state_rows_do_not_depend_on_the_batch():
    sc = tb.default_scenario("light-dark")
    B = 6
    batch = sc.sample_true_state(B, generator=RowRNG.from_generator(torch.Generator().manual_seed(2), B))
    for j in (0, 4):
        one = sc.sample_true_state(1, generator=RowRNG.from_generator(torch.Generator().manual_seed(2), 1,
                                                                      row_ids=torch.tensor([j])))
        assert torch.equal(one[0], batch[j])
    model = sc.make_model()
    pol = make_planner("rollout", model)
    full = tb.simulate(sc, pol, trials=4, steps=8, seed=3, record=False)
    alone = tb.simulate(sc, pol, trials=1, steps=8, seed=3, record=False, trial_ids=torch.tensor([2]))
    assert torch.equal(alone.states[0, 0], full.states[2, 0])
    torch.testing.assert_close(alone.states[0], full.states[2], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(alone.means[0], full.means[2], rtol=1e-12, atol=1e-12)


def test_no_x0_std_is_bit_identical_to_a_known_start():
    """x0_std None or zeros: the true states are x0 and the parameter draws of tag 7 (no extra draw), and
    whole closed loops are the same bits."""
    B = 5
    for sc in (tb.default_scenario(), tb.default_scenario("planar-manipulation")):
        model = sc.make_model()
        rng = RowRNG.from_generator(torch.Generator().manual_seed(9), B)
        z = rng.normal((7,), len(sc.param_mean), dtype=f64)
        p = torch.tensor(sc.param_mean, dtype=f64) + torch.tensor(sc.param_std, dtype=f64) * z
        expect = torch.cat([torch.tensor(sc.x0, dtype=f64).expand(B, -1), model.params_from_physical(p)], -1)
        for x0_std in (None, (0.0,) * len(sc.x0)):
            s = sc.replace(x0_std=x0_std).sample_true_state(B, generator=torch.Generator().manual_seed(9))
            assert torch.equal(s, expect)
    sc = tb.default_scenario()
    pol = make_planner("rollout", sc.make_model())
    a = tb.simulate(sc, pol, trials=3, steps=10, seed=1, record=False)
    b = tb.simulate(sc.replace(x0_std=(0.0, 0.0)), pol, trials=3, steps=10, seed=1, record=False)
    assert torch.equal(a.states, b.states) and torch.equal(a.means, b.means) and torch.equal(a.covs, b.covs)


@pytest.mark.parametrize("bad", [(1.0,), (1.0, 2.0, 3.0), (-0.1, 1.0), (math.nan, 1.0), (math.inf, 1.0),
                                 (1e300, 1.0), "ab", 2.0])
def test_bad_x0_std_names_the_field(bad):
    with pytest.raises(ValueError, match="scenario.x0_std"):
        tb.Scenario(x0_std=bad)


def test_x0_std_serialises_and_replaces():
    sc = tb.default_scenario("light-dark")
    d = sc.to_dict()
    assert d["x0_std"] == [0.0, 2.0] and tb.Scenario().to_dict()["x0_std"] is None
    assert tb.Scenario(**d) == sc
    assert sc.replace(x0_std=[1.0, 1.0]).x0_std == (1.0, 1.0)


# ----- the default light-dark scenario ------------------------------------------------------------------
def test_default_scenario_and_a_short_mpc_closed_loop():
    sc = tb.default_scenario("light-dark")
    model = sc.make_model()
    assert isinstance(model, LightDark1D) and tb.scenarios.MODELS["light-dark"] is LightDark1D
    assert sc.x0 == (0.0, 10.0) and sc.x0_std == (0.0, 2.0) and sc.measurement_noise_std == 1.0
    assert sc.filter == "ukf" and sc.model_options == {"param_form": "inverse"}
    assert model.config()["light_position"] == 15.0 and model.config()["sensor_scale"] == 1.0
    sc.model_options["param_form"] = "mass"  # a scenario's options are its own, not the class's preset
    assert tb.default_scenario("light-dark").model_options == {"param_form": "inverse"}
    sc = tb.default_scenario("light-dark")
    tr = tb.simulate(sc, make_planner("mpc", model), trials=2, steps=5, seed=0, record=False)
    assert tr.rewards.shape == (2, 5) and bool(torch.isfinite(tr.rewards).all())
    assert bool(torch.isfinite(tr.means).all()) and tr.observations.shape == (2, 5, 1)
    assert not torch.equal(tr.states[0, 0, :2], tr.states[1, 0, :2])  # the start positions are drawn
