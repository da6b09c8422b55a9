"""A light-dark domain on the 1D double integrator: the position sensor is good only near a light.

After Platt, Tedrake, Kaelbling and Lozano-Perez, "Belief space planning assuming maximum likelihood
observations", RSS 2010, with an unknown mass, so that the task stays one of active parameter estimation.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .double_integrator import DoubleIntegrator1D

__all__ = ["LightDark1D"]


def _positive(name: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v < math.inf):
        raise ValueError(f"{name}: expected a finite number > 0, got {v!r}")
    return float(v)


class LightDark1D(DoubleIntegrator1D):
    """The 1D double integrator with one position reading whose quality depends on the position.

    Dynamics, state x = (v, p), parameter m (or theta = 1/m with ``param_form="inverse"``), force f, bounds,
    reward and the closed-form dynamics Jacobian are those of :class:`DoubleIntegrator1D`. The observation
    is one number z instead of (v, p).

    Platt et al.'s sensor reads z = p + w, w ~ N(0, sigma(p)^2), with

        sigma(p)^2 = a (p - p_light)^2 + c,

    small at the light p_light and growing with the distance from it. The filters here take a constant
    measurement noise R, so the model reads the same information through a transformed observation with
    constant noise:

        z = phi(p) + w0,   w0 ~ N(0, sigma0^2),   phi(p) = (sigma0 / sqrt(a)) asinh(sqrt(a / c) (p - p_light)).

    Fisher information: phi'(p) = (sigma0 / sqrt(a)) sqrt(a / c) / sqrt(1 + (a / c) (p - p_light)^2)
    = sigma0 / sqrt(c + a (p - p_light)^2) = sigma0 / sigma(p), so a homoscedastic Gaussian reading of phi(p)
    carries phi'(p)^2 / sigma0^2 = 1 / sigma(p)^2 about p, exactly the H^T R^-1 H = 1 / sigma(p)^2 that an
    EKF (and Platt's maximum-likelihood-observation planner) takes from Platt's sensor at the same point.
    sigma0 cancels: ``light_slope`` (a) and ``light_floor`` (c) alone set the sensor's quality, and
    sigma0 only the units of z.

    What differs is everything beyond the linearisation. The likelihood of z here is Gaussian in z with a
    fixed width while the mean phi(p) flattens away from the light, so the posterior over p is skewed and
    heavy-tailed there (phi is ~log |p - p_light|), where Platt's is Gaussian in z = p with a width that
    grows; and Platt's exact Fisher information has an extra term (d sigma^2 / dp)^2 / (2 sigma^4) from the
    variance's dependence on p (which an EKF ignores), this one has none. phi is monotone, so a reading
    locates p on one side or the other of the light, as Platt's does.

    Args:
        process_noise_std, param_drift_std, reward, b_form, dt, u_max, mass_lower, param_form, dtype: as
            :class:`DoubleIntegrator1D` (defaults 0.1, 1e-3, ``"l1"``, ``"paper"``, 0.1 s, 300, 1.0,
            ``"mass"``, float64).
        measurement_noise_std: sigma0, the std of w0 (> 0; default 1). phi's scale is the sigma0 the model
            is built with; replacing the buffer later (noise fitting) changes R, not phi, so the information
            then is (sigma0 / sigma_R)^2 / sigma(p)^2.
        light_position: p_light (default 15.0: 5 m behind the start p = 10, off the path to the goal 0, as
            Platt et al.'s light lies beyond the start; under the L1 reward the detour does not pay here:
            docs/results.md, "Value of information").
        light_slope: a (default 0.5, Platt et al.'s): sigma(p) = 3.5 at the start, 10.6 at the goal.
        light_floor: c (default 0.01): sigma(p_light) = 0.1, the process noise's std per step.
    """

    observation_names = ("z",)
    constant_observation_jacobian = False
    #: the preset of ``default_scenario("light-dark")``: the 1D task with an uncertain start position
    #: (std 2) and the mass prior of Table I; filter and parameter form from the consistency table
    #: (docs/models.md, "Light-dark")
    scenario_defaults = {"x0": (0.0, 10.0), "x0_std": (0.0, 2.0), "param_mean": (5.0,),
                         "param_std": (math.sqrt(10.0),), "process_noise_std": 0.1, "measurement_noise_std": 1.0,
                         "steps": 100, "model_options": {"param_form": "inverse"}, "filter": "ukf"}

    def __init__(self, *, process_noise_std=0.1, measurement_noise_std=1.0, param_drift_std=1e-3,
                 reward: str = "l1", b_form: str = "paper", dt: float = 0.1, u_max: float = 300.0,
                 mass_lower: float = 1.0, param_form: str = "mass", light_position: float = 15.0,
                 light_slope: float = 0.5, light_floor: float = 0.01,
                 dtype: torch.dtype = torch.float64) -> None:
        if isinstance(light_position, bool) or not isinstance(light_position, (int, float)) or \
                not math.isfinite(light_position):
            raise ValueError(f"light_position: expected a finite number, got {light_position!r}")
        a = _positive("light_slope", light_slope)
        c = _positive("light_floor", light_floor)
        super().__init__(process_noise_std=process_noise_std, measurement_noise_std=measurement_noise_std,
                         param_drift_std=param_drift_std, reward=reward, b_form=b_form, dt=dt, u_max=u_max,
                         mass_lower=mass_lower, param_form=param_form, dtype=dtype)
        sigma0 = float(self.measurement_noise_std[0])
        if not sigma0 > 0:
            raise ValueError(f"measurement_noise_std: expected a number > 0 (sigma0, the scale of the light-dark "
                             f"reading z = phi(p) + w0), got {sigma0!r}")
        self.light_position, self.light_slope, self.light_floor = float(light_position), a, c
        self.sensor_scale = sigma0
        self._phi_scale = sigma0 / math.sqrt(a)  # phi = scale * asinh(k (p - p_light))
        self._k = math.sqrt(a / c)

    def observe(self, s: Tensor, u: Tensor) -> Tensor:
        """z = phi(p) (B, 1) for s: (B, S), u: (B, U)."""
        return self._phi_scale * torch.asinh(self._k * (s[:, 1:2] - self.light_position))

    def sensor_std(self, p: Tensor) -> Tensor:
        """Platt et al.'s sensor std sigma(p) = sqrt(a (p - p_light)^2 + c), p: (...) -> (...)."""
        d = p - self.light_position
        return torch.sqrt(self.light_slope * d * d + self.light_floor)

    def extra_config(self) -> dict:
        return {**super().extra_config(), "light_position": self.light_position, "light_slope": self.light_slope,
                "light_floor": self.light_floor, "sensor_scale": self.sensor_scale}
