"""The 1D double integrator of Sec. V-A with an unknown mass."""

from __future__ import annotations

import torch
from torch import Tensor

from .base import Model
from .param_forms import InverseParams

__all__ = ["DoubleIntegrator1D"]

B_FORMS = ("paper", "physical")


class DoubleIntegrator1D(InverseParams, Model):
    """A point mass pushed by a force along a line, mass unknown.

    State x = (v, p) (velocity first, as in the paper's A matrix), parameter m, action f, observation
    (v, p):

        v' = v + dt/m * f
        p' = p + dt * v + b2(m) * f,      b2 = (dt/m)^2 as printed (``b_form="paper"``)
                                            or dt^2/(2m) (``b_form="physical"``)
        m' = m

    The printed b2 = (dt/m)^2 is dimensionally odd (the paper's code marks it as a known issue); it is the
    default so that results compare with the paper's figures.

    ``param_form="inverse"`` estimates theta = 1/m instead (parameter ``inv_m``, bounds 0 <= theta <=
    1/mass_lower): v' = v + dt theta f, p' = p + dt v + (dt theta)^2 f (or dt^2 theta / 2 f). The mappings of
    prior, bounds, drift and the reported mass are in :mod:`torchbamdp.models.param_forms`.

    Args:
        process_noise_std: sigma of Q = sigma^2 I on (v, p). Default 0.1.
        measurement_noise_std: std of the observation noise; the paper's true system has 0.
        param_drift_std: std of the random-walk drift of m in the filter (variance 1e-6 by default).
        reward: ``"l1"`` or ``"l2"``; weights R_pos = -10, R_vel = -3, R_u = -1 (Table I).
        b_form: ``"paper"`` or ``"physical"``.
        dt: time step (0.1 s). u_max: force bound (300). mass_lower: lower bound on m (1.0).
        param_form: ``"mass"`` (default, the paper) or ``"inverse"``.
        dtype: float64 by default.
    """

    state_names = ("v", "p")
    table_i_preset = "1d"
    param_names = ("m",)
    action_names = ("f",)
    observation_names = ("v", "p")
    constant_observation_jacobian = True
    param_form = "mass"
    _physical_names = ("m",)
    _inverted = (0,)

    def __init__(self, *, process_noise_std=0.1, measurement_noise_std=0.0, param_drift_std=1e-3,
                 reward: str = "l1", b_form: str = "paper", dt: float = 0.1, u_max: float = 300.0,
                 mass_lower: float = 1.0, param_form: str = "mass", dtype: torch.dtype = torch.float64) -> None:
        if b_form not in B_FORMS:
            raise ValueError(f"b_form: expected one of {B_FORMS}, got {b_form!r}")
        if not (isinstance(mass_lower, (int, float)) and mass_lower > 0):
            raise ValueError(f"mass_lower: expected a number > 0 (the dynamics divide by the mass), got {mass_lower!r}")
        self._check_form(param_form)
        self.b_form = b_form
        self.param_form = param_form
        lower, upper = self._form_bounds([mass_lower])
        super().__init__(dt=dt, process_noise_std=process_noise_std, measurement_noise_std=measurement_noise_std,
                         param_drift_std=param_drift_std, param_lower=lower, param_upper=upper, u_max=u_max,
                         state_reward_weights=[-3.0, -10.0], action_reward_weights=[-1.0],
                         position_index=[1], velocity_index=[0], reward=reward, dtype=dtype,
                         param_names=("inv_m",) if param_form == "inverse" else None)

    def dynamics(self, s: Tensor, u: Tensor) -> Tensor:
        v, p, m = s[:, 0], s[:, 1], s[:, 2]
        f = u[:, 0]
        a = self.dt * m if self.param_form == "inverse" else self.dt / m
        b2 = a * a if self.b_form == "paper" else self.dt * a / 2
        return torch.stack([v + a * f, p + self.dt * v + b2 * f, m], dim=-1)

    def dynamics_and_jacobian(self, s: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """The dynamics and their Jacobian in closed form (the filters' fast path: autograd's forward and
        backward cost ~4x as much at B = 1, docs/benchmarks.md). With q the parameter (m or theta),
        a = dt/m or dt theta and b2 = a^2 or dt a / 2: value = A s + (a f, b2 f, 0) and
        F = A + f (da/dq, db2/dq, 0) e_q^T, A = [[1, 0, 0], [dt, 1, 0], [0, 0, 1]]; both as one product of
        the four varying terms with a constant matrix (few operations: what B = 1 costs)."""
        q, f = s[:, 2], u[:, 0]
        dt = self.dt
        if self.param_form == "inverse":
            a = dt * q
            fda = dt * f
        else:
            a = dt / q
            fda = -(a / q) * f
        if self.b_form == "paper":
            b2 = a * a
            fdb2 = (2 * a) * fda
        else:
            b2 = (0.5 * dt) * a
            fdb2 = (0.5 * dt) * fda
        A, At, E = self._linear_parts(s)
        out = torch.stack([a * f, b2 * f, fda, fdb2], dim=-1) @ E  # (B, 12): value terms, then F - A
        value = s @ At + out[:, :3]
        return value, (out[:, 3:] + A.view(1, 9)).view(-1, 3, 3)

    def _linear_parts(self, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(A (3, 3), A^T, E (4, 12)): E places (a f, b2 f, f da/dq, f db2/dq) at value[0], value[1], F[0, 2],
        F[1, 2]; cached per dtype and device."""
        key = (like.dtype, like.device)
        cache = self.__dict__.setdefault("_jac_cache", {})
        hit = cache.get(key)
        if hit is None:
            A = torch.tensor([[1.0, 0.0, 0.0], [self.dt, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=like.dtype,
                             device=like.device)
            E = torch.zeros(4, 12, dtype=like.dtype, device=like.device)
            E[0, 0] = E[1, 1] = E[2, 3 + 2] = E[3, 3 + 5] = 1.0
            hit = cache[key] = (A, A.T.contiguous(), E)
        return hit

    def observe(self, s: Tensor, u: Tensor) -> Tensor:
        return s[:, :2]

    def extra_config(self) -> dict:
        return {"b_form": self.b_form, "param_form": self.param_form}
