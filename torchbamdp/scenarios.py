"""Experiment scenarios as data: the model settings, the initial belief and the prior of the true parameters."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Mapping

import torch

from .belief import Belief
from .models.base import Model
from .models.double_integrator import DoubleIntegrator1D
from .models.planar import PlanarManipulation
from .random import RowRNG

__all__ = ["Scenario", "MODELS", "default_scenario"]

MODELS = {"double-integrator": DoubleIntegrator1D, "planar-manipulation": PlanarManipulation}


@dataclass(frozen=True)
class Scenario:
    """One closed-loop experiment setting (the paper is silent on most of these; see docs/scenarios.md).

    Attributes:
        model: ``"double-integrator"`` or ``"planar-manipulation"``.
        process_noise_std: sigma of Q = sigma^2 I on the physical state, in the true system and the filter.
        param_mean: prior mean of the unknown parameters (P,), the filter's initial estimate.
        param_std: prior standard deviation of each parameter (P,). The true parameters of each trial are
            drawn from N(param_mean, diag(param_std^2)) and held at the lower bounds.
        x0: the initial physical state (X,), observed exactly at t = 0 (zero initial covariance on x).
        reward: ``"l1"`` or ``"l2"``.
        steps: closed-loop steps per trial (T).
        trials: trials per case.
        param_drift_std: parameter random-walk std in the filter and the belief MDP (the true parameters are
            constant). 1e-3, i.e. variance 1e-6.
        measurement_noise_std: observation noise of the true system (0 in the paper; the filter floors its
            R at ``EKFConfig.min_measurement_var``).
        model_options: extra model keywords (``b_form`` for the 1D model, ``torque_form`` for the planar one,
            ``param_form`` (``"mass"`` or ``"inverse"``) for both). ``param_mean``, ``param_std`` and
            ``param_drift_std`` stay physical; the model maps them to its coordinates.
        filter: the filter of every belief update of a run, closed loop and planner (G) alike: ``"ekf"``,
            ``"iekf"`` or ``"ukf"`` with its default config (:meth:`make_filter`).
    """

    model: str = "double-integrator"
    process_noise_std: float = 0.1
    param_mean: tuple[float, ...] = (5.0,)
    param_std: tuple[float, ...] = (math.sqrt(10.0),)
    x0: tuple[float, ...] = (0.0, 10.0)
    reward: str = "l1"
    steps: int = 100
    trials: int = 30
    param_drift_std: float = 1e-3
    measurement_noise_std: float = 0.0
    model_options: Mapping[str, Any] = field(default_factory=dict)
    filter: str = "ekf"

    def __post_init__(self) -> None:
        from .filters import FILTERS

        if self.filter not in FILTERS:
            raise ValueError(f"scenario.filter: expected one of {tuple(FILTERS)}, got {self.filter!r}")
        if self.model not in MODELS:
            raise ValueError(f"scenario.model: expected one of {sorted(MODELS)}, got {self.model!r}")
        for name in ("process_noise_std", "param_drift_std", "measurement_noise_std"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v >= 0 and math.isfinite(v)):
                raise ValueError(f"scenario.{name}: expected a finite number >= 0, got {v!r}")
        object.__setattr__(self, "param_mean", tuple(float(v) for v in self.param_mean))
        object.__setattr__(self, "param_std", tuple(float(v) for v in self.param_std))
        object.__setattr__(self, "x0", tuple(float(v) for v in self.x0))
        cls = MODELS[self.model]
        p, x = len(cls.param_names), len(cls.state_names)
        if len(self.param_mean) != p or len(self.param_std) != p:
            raise ValueError(f"scenario.param_mean/param_std: expected {p} values for {cls.param_names}, got "
                             f"{len(self.param_mean)} and {len(self.param_std)}")
        if any(s < 0 or not math.isfinite(s) for s in self.param_std):
            raise ValueError(f"scenario.param_std: expected finite numbers >= 0, got {self.param_std}")
        if len(self.x0) != x:
            raise ValueError(f"scenario.x0: expected {x} values for {cls.state_names}, got {len(self.x0)}")
        for name in ("steps", "trials"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"scenario.{name}: expected an integer >= 1, got {v!r}")

    def replace(self, **changes) -> "Scenario":
        return replace(self, **changes)

    def with_mass_std(self, std: float) -> "Scenario":
        """The same scenario with the first parameter's (the mass's) prior std set to ``std``."""
        return replace(self, param_std=(float(std),) + self.param_std[1:])

    def make_model(self, *, dtype: torch.dtype = torch.float64, for_filter: bool = True) -> Model:
        """The model the filter and planners use (``for_filter``) or the true system (no drift, exact R)."""
        cls = MODELS[self.model]
        model = cls(process_noise_std=self.process_noise_std, measurement_noise_std=self.measurement_noise_std,
                    param_drift_std=self.param_drift_std if for_filter else 0.0, reward=self.reward, dtype=dtype,
                    **dict(self.model_options))
        if for_filter and model.param_form != "mass":  # the physical drift in the model's coordinates
            model.param_drift_std = model.drift_from_physical(
                model.param_drift_std.clone(), torch.tensor(self.param_mean, dtype=dtype))
        return model

    def make_filter(self, model: Model | None = None, **config):
        """The scenario's filter (``self.filter``) for ``model`` (default ``self.make_model()``); keywords
        override fields of its config."""
        from .filters import make_filter

        return make_filter(self.filter, model if model is not None else self.make_model(), **config)

    def initial_belief(self, batch: int, *, dtype: torch.dtype = torch.float64,
                       device: torch.device | str | None = None) -> Belief:
        """b_0: mean (x0, param_mean), covariance diag(0, param_std^2), repeated ``batch`` times (an inverse
        parameter form maps the prior: ``Model.prior_moments``)."""
        pm = torch.tensor(self.param_mean, dtype=torch.float64)
        pv = torch.tensor(self.param_std, dtype=torch.float64) ** 2
        if self.model_options.get("param_form", "mass") != "mass":
            pm, pv = self.make_model().prior_moments(pm, pv.sqrt())
        mean = torch.cat([torch.tensor(self.x0, dtype=torch.float64), pm]).to(dtype=dtype, device=device)
        var = torch.cat([torch.zeros(len(self.x0), dtype=torch.float64), pv]).to(dtype=dtype, device=device)
        return Belief(mean.expand(batch, -1).clone(), torch.diag_embed(var.expand(batch, -1)).clone())

    def sample_true_state(self, batch: int, *, generator: torch.Generator | RowRNG, model: Model | None = None,
                          dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """True augmented states s_0 (B, S): x0 and physical parameters drawn from the prior, held at the
        bounds, in the model's coordinates (``Model.params_from_physical``)."""
        model = model or self.make_model(dtype=dtype)
        rng = generator if isinstance(generator, RowRNG) else RowRNG.from_generator(generator, batch)
        z = rng.normal((7,), len(self.param_mean), dtype=dtype)
        p = torch.tensor(self.param_mean, dtype=dtype) + torch.tensor(self.param_std, dtype=dtype) * z
        x = torch.tensor(self.x0, dtype=dtype).expand(batch, -1)
        return torch.cat([x, model.params_from_physical(p)], -1)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["model_options"] = dict(self.model_options)
        return d


def default_scenario(model: str = "double-integrator") -> Scenario:
    """The default 1D scenario of the core issue, or the planar one (docs/scenarios.md), each with the filter
    and parameter form chosen from the consistency table (docs/results.md, "Filter consistency").

    1D: the EKF on theta = 1/m (``param_form="inverse"``): the share of |error| > 3 std stays at 0.25%
    (the EKF on m: 12-24%), at the EKF's speed. ``Scenario()`` itself is the paper's literal setting (EKF on m).
    """
    if model == "double-integrator":
        return Scenario(model_options={"param_form": "inverse"}, filter="ekf")
    if model == "planar-manipulation":
        return Scenario(model="planar-manipulation", param_mean=(5.0, 2.0, 2.0, 0.5, 0.5),
                        param_std=(math.sqrt(10.0), math.sqrt(10.0), math.sqrt(10.0), 0.5, 0.5),
                        x0=(10.0, 10.0, 1.0, 0.0, 0.0, 0.0))
    raise ValueError(f"model: expected one of {sorted(MODELS)}, got {model!r}")
