"""A torque-driven pendulum with an unknown length: a nonlinear user model in ~40 lines."""

from __future__ import annotations

import torch
from torch import Tensor

from ..models.base import Model

__all__ = ["Pendulum"]


class Pendulum(Model):
    """A point mass on a rigid rod of unknown length l, driven by a torque tau at the pivot.

    State x = (theta, omega) (angle from hanging down, angular rate), parameter l, action tau, observation
    theta. Semi-implicit Euler with step dt:

        omega' = omega + dt * (-(g / l) sin(theta) - c omega + tau / (mass l^2))
        theta' = theta + dt * omega'
        l' = l

    The length enters the gravity and the inertia terms differently, so the controller's torque moves the
    estimate (actively exciting the system helps). Reward weights (-1, -0.1) on (theta, omega), -0.01 on tau.

    Args:
        process_noise_std, measurement_noise_std, param_drift_std, reward, dtype: as every Model (the
            keywords :class:`~torchbamdp.Scenario` passes to a factory).
        dt: time step (0.05 s). mass: bob mass (1 kg). g: gravity (9.81). damping: c (0.1 / s).
        u_max: torque bound (20 N m). length_lower: lower bound on l (0.1 m).
    """

    state_names = ("theta", "omega")
    table_i_preset = "1d"  # plan with Table I's 1D settings (planners.presets); None would warn
    param_names = ("length",)
    action_names = ("torque",)
    observation_names = ("theta",)
    constant_observation_jacobian = True
    #: what ``Scenario(model=Pendulum)`` (and ``default_scenario``, the CLI's ``--model``) takes for the fields
    #: not given: the prior, initial state, noise, horizon and the filter. The UKF: the length enters as g / l
    #: and 1 / l^2, and the EKF's linearisation is overconfident there (2000 trials of 40 steps under the
    #: position controller: 13-30% of length errors beyond 3 std from step 5 on, mean NEES up to 236; the UKF
    #: 0.15-1.3%, mean NEES 0.88-1.12: ``torchbamdp.filters.consistency``, tests/test_bad_input.py)
    scenario_defaults = {"x0": (1.0, 0.0), "param_mean": (1.0,), "param_std": (0.3,),
                         "process_noise_std": 0.01, "measurement_noise_std": 0.01, "steps": 40, "filter": "ukf"}

    def __init__(self, *, process_noise_std=0.01, measurement_noise_std=0.01, param_drift_std=1e-3,
                 reward: str = "l1", dt: float = 0.05, mass: float = 1.0, g: float = 9.81, damping: float = 0.1,
                 u_max: float = 20.0, length_lower: float = 0.1, dtype: torch.dtype = torch.float64) -> None:
        super().__init__(dt=dt, process_noise_std=process_noise_std, measurement_noise_std=measurement_noise_std,
                         param_drift_std=param_drift_std, param_lower=[length_lower], u_max=u_max,
                         state_reward_weights=[-1.0, -0.1], action_reward_weights=[-0.01],
                         position_index=[0], velocity_index=[1], reward=reward, dtype=dtype)
        self.mass, self.g, self.damping = float(mass), float(g), float(damping)

    def dynamics(self, s: Tensor, u: Tensor) -> Tensor:
        theta, omega, length = s[:, 0], s[:, 1], s[:, 2]
        acc = -(self.g / length) * torch.sin(theta) - self.damping * omega + u[:, 0] / (self.mass * length ** 2)
        omega_next = omega + self.dt * acc
        return torch.stack([theta + self.dt * omega_next, omega_next, length], dim=-1)

    def observe(self, s: Tensor, u: Tensor) -> Tensor:
        return s[:, :1]

    def extra_config(self) -> dict:
        return {"mass": self.mass, "g": self.g, "damping": self.damping}
