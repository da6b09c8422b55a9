import math
import re
from pathlib import Path

import pytest
import torch

from torchbamdp.filters import value_and_jacobian
from torchbamdp.models import DoubleIntegrator1D, LightDark1D, LinearGaussianModel, PlanarManipulation, check_model
from helpers import make_spring

ALL_MODELS = [
    lambda: DoubleIntegrator1D(),
    lambda: DoubleIntegrator1D(b_form="physical", reward="l2"),
    lambda: PlanarManipulation(),
    lambda: PlanarManipulation(torque_form="paper", reward="l2"),
    make_spring,
    lambda: LightDark1D(),
    lambda: LightDark1D(param_form="inverse", light_position=-3.0),
]


@pytest.mark.parametrize("make", ALL_MODELS)
def test_check_model_passes_on_every_model(make):
    check_model(make())


def test_check_model_catches_a_broken_model():
    class Broken(DoubleIntegrator1D):
        def dynamics(self, s, u):  # drifts the mass: breaks the contract
            out = super().dynamics(s, u)
            return torch.cat([out[:, :2], out[:, 2:] * 1.01], -1)

    with pytest.raises(AssertionError, match="parameter block"):
        check_model(Broken())

    class Liar(PlanarManipulation):
        constant_observation_jacobian = True

    with pytest.raises(AssertionError, match="constant_observation_jacobian"):
        check_model(Liar())


def test_double_integrator_jacobian_equals_analytic():
    dt = 0.1
    for form in ("paper", "physical"):
        m = DoubleIntegrator1D(b_form=form)
        s = torch.tensor([[1.5, -2.0, 3.0], [0.2, 4.0, 1.2]], dtype=torch.float64)
        u = torch.tensor([[40.0], [-120.0]], dtype=torch.float64)
        _, F = value_and_jacobian(m.dynamics, s, u, 3)
        for b in range(2):
            mass, f = s[b, 2], u[b, 0]
            db2 = -2 * dt**2 * f / mass**3 if form == "paper" else -dt**2 * f / (2 * mass**2)
            expect = torch.tensor([[1, 0, -dt * f / mass**2], [dt, 1, db2], [0, 0, 1]], dtype=torch.float64)
            torch.testing.assert_close(F[b], expect, rtol=1e-12, atol=1e-12)
        _, H = value_and_jacobian(m.observe, s, u, 2)
        torch.testing.assert_close(H, torch.eye(2, 3, dtype=torch.float64).expand(2, 2, 3))


def _planar_analytic(s, u, dt):
    px, py, th, vx, vy, om, m, mu, J, rx, ry = s.tolist()
    fx, fy, T = u.tolist()
    c, sn = math.cos(th), math.sin(th)
    rwx, rwy = c * rx - sn * ry, sn * rx + c * ry
    tau = T + rwx * fy - rwy * fx
    dtau_dth = -rwy * fy - rwx * fx
    dtau_drx, dtau_dry = c * fy - sn * fx, -sn * fy - c * fx
    F = torch.eye(11, dtype=torch.float64)
    for i in range(3):
        F[i, 3 + i] = dt
    F[3, 3] = 1 - dt * mu / m
    F[3, 6] = -dt * (fx - mu * vx) / m**2
    F[3, 7] = -dt * vx / m
    F[4, 4] = 1 - dt * mu / m
    F[4, 6] = -dt * (fy - mu * vy) / m**2
    F[4, 7] = -dt * vy / m
    F[5, 2] = dt * dtau_dth / J
    F[5, 8] = -dt * tau / J**2
    F[5, 9] = dt * dtau_drx / J
    F[5, 10] = dt * dtau_dry / J
    H = {}
    H[0] = [1, 0, -rwy, 0, 0, 0, 0, 0, 0, c, -sn]
    H[1] = [0, 1, rwx, 0, 0, 0, 0, 0, 0, sn, c]
    H[5] = [0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0]
    H[8] = [0, 0, dtau_dth / J, 0, 0, 0, 0, 0, -tau / J**2, dtau_drx / J, dtau_dry / J]
    # v_x of the grip point: v_x - omega * r_wy
    H[3] = [0, 0, -om * rwx, 1, 0, -rwy, 0, 0, 0, -om * sn, -om * c]
    return F, {k: torch.tensor(v, dtype=torch.float64) for k, v in H.items()}


def test_planar_jacobians_equal_analytic():
    m = PlanarManipulation()
    g = torch.Generator().manual_seed(3)
    s = torch.randn(4, 11, generator=g, dtype=torch.float64)
    s[:, 6:9] = 1.5 + torch.rand(4, 3, generator=g, dtype=torch.float64)
    u = 50 * torch.randn(4, 3, generator=g, dtype=torch.float64)
    _, F = value_and_jacobian(m.dynamics, s, u, 11)
    _, H = value_and_jacobian(m.observe, s, u, 9)
    for b in range(4):
        Fa, Ha = _planar_analytic(s[b], u[b], m.dt)
        torch.testing.assert_close(F[b], Fa, rtol=1e-10, atol=1e-10)
        for row, expect in Ha.items():
            torch.testing.assert_close(H[b, row], expect, rtol=1e-10, atol=1e-10)


def test_planar_torque_form_paper_flips_the_fx_lever():
    s = torch.zeros(1, 11, dtype=torch.float64)
    s[0, 6:11] = torch.tensor([2.0, 1.0, 4.0, 0.0, 0.5])  # r = (0, 0.5): force along x makes torque -0.5 F_x
    u = torch.tensor([[10.0, 0.0, 0.0]], dtype=torch.float64)
    phys = PlanarManipulation().dynamics(s, u)[0, 5]
    paper = PlanarManipulation(torque_form="paper").dynamics(s, u)[0, 5]
    assert phys.item() == pytest.approx(0.1 * (-0.5 * 10) / 4)
    assert paper.item() == pytest.approx(-phys.item())


def test_rewards_match_table_one():
    m = DoubleIntegrator1D()
    s = torch.tensor([[2.0, -3.0, 5.0]], dtype=torch.float64)
    u = torch.tensor([[-4.0]], dtype=torch.float64)
    assert m.reward(s, u).item() == pytest.approx(-3 * 2 - 10 * 3 - 4)
    m2 = DoubleIntegrator1D(reward="l2")
    assert m2.reward(s, u).item() == pytest.approx(-3 * 4 - 10 * 9 - 16)
    pm = PlanarManipulation()
    x = torch.tensor([[1.0, -2.0, 0.5, 1.0, 0.0, -1.0]], dtype=torch.float64)
    assert pm.reward(x, torch.tensor([[10.0, 0.0, -20.0]], dtype=torch.float64)).item() == pytest.approx(
        -(1 + 2 + 0.5 + 1 + 1) - 0.1 * 30)


@pytest.mark.parametrize("kw,field", [
    (dict(reward="l3"), "reward"),
    (dict(process_noise_std=-1.0), "process_noise_std"),
    (dict(process_noise_std=[0.1, 0.2, 0.3]), "process_noise_std"),
    (dict(b_form="exact"), "b_form"),
    (dict(u_max=0.0), "u_max"),
])
def test_bad_model_settings_name_the_field(kw, field):
    with pytest.raises(ValueError, match=re.escape(field)):
        DoubleIntegrator1D(**kw)


def test_linear_model_matrix_shape_is_checked():
    bad = LinearGaussianModel(lambda p: torch.zeros(p.shape[0], 3, 3, dtype=p.dtype), torch.zeros(2, 1),
                              torch.eye(2), state_names=("a", "b"), param_names=("k",), action_names=("f",),
                              observation_names=("a", "b"))
    with pytest.raises(ValueError, match=r"A\(p\): expected shape \(2, 2, 2\)"):
        bad.dynamics(torch.zeros(2, 3, dtype=torch.float64), torch.zeros(2, 1, dtype=torch.float64))


def test_readme_linear_model_example_runs_in_at_most_15_lines():
    text = (Path(__file__).parents[1] / "README.md").read_text()
    block = re.search(r"```python\n(# your own model.*?)```", text, re.S).group(1)
    assert len(block.strip().splitlines()) <= 15
    ns: dict = {}
    exec(block, ns)
    check_model(ns["spring"])
