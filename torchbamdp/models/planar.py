"""Planar manipulation (Sec. V-B): a robot pushes a box with an unknown mass, friction, inertia and grip point."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .base import Model
from .param_forms import InverseParams

__all__ = ["PlanarManipulation"]

TORQUE_FORMS = ("physical", "paper")


class PlanarManipulation(InverseParams, Model):
    """The box of Sec. V-B, pushed at a point r (body frame) from its centre of mass.

    State x = (p_x, p_y, theta, v_x, v_y, omega) of the centre of mass in the world frame; unknown
    p = (m, mu_v, J, r_x, r_y); action u = (F_x, F_y, T) in the world frame; observation the 9 values
    (p, theta, v, omega, a, alpha) of the grip point, whose position is p + R(theta) r.

    Readings of equations the paper leaves open (also in docs/models.md):

    * Explicit Euler exactly as printed: p' = p + dt v, v' = v + dt a (a from the current state).
    * Friction enters the velocity update, a = (F - mu_v v) / m (eq. force_eq). The printed A matrix has
      no friction term; without it mu_v would act only through the observed acceleration.
    * The lever arm in the world frame is r_w = R(theta) r and the torque is T + r_w x F
      = T + r_wx F_y - r_wy F_x. The printed B^{3,1} = +dt/J (cos(theta) r_y + sin(theta) r_x) has the
      opposite sign of -r_wy; ``torque_form="paper"`` uses it as printed.
    * The grip point r of the force and the sensed point r_b of the measurement equations are the same.
    * Observation: p_g = p + r_w, v_g = v + omega x r_w, alpha = (T + r_w x F) / J,
      a_g = (F - mu_v v)/m + alpha x r_w - omega^2 r_w; evaluated at the state and action handed in
      (in the closed loop: the propagated state and the action just applied).
    * Lower bound 1.0 on m, mu_v and J (Table I); r is unbounded.

    ``param_form="inverse"`` estimates (1/m, mu_v, 1/J, r_x, r_y) (parameters ``inv_m``, ``inv_J`` with
    bounds [0, 1/param_lower]): a = (F - mu_v v) inv_m, alpha = (T + r_w x F) inv_J. Mappings of prior,
    bounds, drift and reporting: :mod:`torchbamdp.models.param_forms`.

    Args:
        process_noise_std: sigma of Q = sigma^2 I on the 6 states. Default 0.1.
        measurement_noise_std: observation noise std (9 values or one); 0 in the paper.
        param_drift_std: random-walk std of the 5 parameters in the filter (variance 1e-6 by default).
        reward: ``"l1"`` or ``"l2"``; R_pos = -1 on (p_x, p_y, theta), R_vel = -1, R_u = -0.1.
        torque_form: ``"physical"`` (default) or ``"paper"``.
        dt: 0.1 s. u_max: 100 on each of F_x, F_y, T. param_lower: lower bound of m, mu_v, J (1.0).
        param_form: ``"mass"`` (default, the paper) or ``"inverse"``.
    """

    state_names = ("p_x", "p_y", "theta", "v_x", "v_y", "omega")
    table_i_preset = "planar"
    param_names = ("m", "mu_v", "J", "r_x", "r_y")
    action_names = ("F_x", "F_y", "T")
    observation_names = ("p_x", "p_y", "theta", "v_x", "v_y", "omega", "a_x", "a_y", "alpha")
    param_form = "mass"
    _physical_names = ("m", "mu_v", "J", "r_x", "r_y")
    _inverted = (0, 2)

    def __init__(self, *, process_noise_std=0.1, measurement_noise_std=0.0, param_drift_std=1e-3,
                 reward: str = "l1", torque_form: str = "physical", dt: float = 0.1, u_max=100.0,
                 param_lower: float = 1.0, param_form: str = "mass", dtype: torch.dtype = torch.float64) -> None:
        if torque_form not in TORQUE_FORMS:
            raise ValueError(f"torque_form: expected one of {TORQUE_FORMS}, got {torque_form!r}")
        if not (isinstance(param_lower, (int, float)) and param_lower > 0):
            raise ValueError(f"param_lower: expected a number > 0 (the dynamics divide by the mass and inertia), "
                             f"got {param_lower!r}")
        self._check_form(param_form)
        self.torque_form = torque_form
        self.param_form = param_form
        inf = math.inf
        lower, upper = self._form_bounds([param_lower, param_lower, param_lower, -inf, -inf])
        super().__init__(dt=dt, process_noise_std=process_noise_std, measurement_noise_std=measurement_noise_std,
                         param_drift_std=param_drift_std, param_lower=lower, param_upper=upper, u_max=u_max,
                         state_reward_weights=[-1.0, -1.0, -1.0, -1.0, -1.0, -1.0],
                         action_reward_weights=[-0.1, -0.1, -0.1], position_index=[0, 1, 2],
                         velocity_index=[3, 4, 5], reward=reward, dtype=dtype,
                         param_names=("inv_m", "mu_v", "inv_J", "r_x", "r_y") if param_form == "inverse" else None)

    def _terms(self, s: Tensor, u: Tensor):
        th, vx, vy = s[:, 2], s[:, 3], s[:, 4]
        m, mu, J, rx, ry = s[:, 6], s[:, 7], s[:, 8], s[:, 9], s[:, 10]
        fx, fy, T = u[:, 0], u[:, 1], u[:, 2]
        c, sn = torch.cos(th), torch.sin(th)
        rwx = c * rx - sn * ry
        rwy = sn * rx + c * ry
        lever = rwx * fy - rwy * fx if self.torque_form == "physical" else rwx * fy + rwy * fx
        if self.param_form == "inverse":  # m, J hold 1/m, 1/J
            alpha = (T + lever) * J
            ax = (fx - mu * vx) * m
            ay = (fy - mu * vy) * m
        else:
            alpha = (T + lever) / J
            ax = (fx - mu * vx) / m
            ay = (fy - mu * vy) / m
        return rwx, rwy, ax, ay, alpha

    def dynamics(self, s: Tensor, u: Tensor) -> Tensor:
        _, _, ax, ay, alpha = self._terms(s, u)
        dt = self.dt
        x, p = s[:, :6], s[:, 6:]
        pos = x[:, :3] + dt * x[:, 3:6]
        vel = x[:, 3:6] + dt * torch.stack([ax, ay, alpha], dim=-1)
        return torch.cat([pos, vel, p], dim=-1)

    def observe(self, s: Tensor, u: Tensor) -> Tensor:
        rwx, rwy, ax, ay, alpha = self._terms(s, u)
        px, py, th, vx, vy, om = s[:, 0], s[:, 1], s[:, 2], s[:, 3], s[:, 4], s[:, 5]
        om2 = om * om
        return torch.stack([
            px + rwx, py + rwy, th,
            vx - om * rwy, vy + om * rwx, om,
            ax - alpha * rwy - om2 * rwx, ay + alpha * rwx - om2 * rwy, alpha,
        ], dim=-1)

    def extra_config(self) -> dict:
        return {"torque_form": self.torque_form, "param_form": self.param_form}
