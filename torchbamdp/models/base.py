"""The model contract: what every system handed to the EKF, the belief MDP and the planners provides."""

from __future__ import annotations

import abc
import math
from typing import ClassVar, Sequence

import torch
from torch import Tensor, nn

__all__ = ["Model", "REWARDS"]

REWARDS = ("l1", "l2")


_SQUARE_MAX = 1e150  # noise levels and bounds are squared (covariances, L2 rewards): keep the squares finite


def _as_vector(name: str, value, n: int, dtype: torch.dtype, *, nonneg: bool = True, finite: bool | str = True
               ) -> Tensor:
    """A float, a sequence of length n or a tensor broadcastable to (n,) -> (n,) tensor; ``finite``: every
    entry in [-1e150, 1e150] (``"lower"`` also allows -inf, for lower bounds; ``"upper"`` +inf)."""
    t = value if isinstance(value, Tensor) else torch.as_tensor(value, dtype=dtype)
    if t.ndim > 1 or (t.ndim == 1 and t.shape[0] not in (1, n)):
        raise ValueError(f"{name}: expected a number or {n} numbers, got shape {tuple(t.shape)}")
    t = t.to(dtype)
    if bool(torch.isnan(t).any()) or (nonneg and bool((t < 0).any())):
        raise ValueError(f"{name}: expected {'non-negative ' if nonneg else ''}numbers, got {t.tolist()}")
    d = t.detach()
    too_big = (d > _SQUARE_MAX) if finite == "lower" else (d < -_SQUARE_MAX) if finite == "upper" else \
        (d.abs() > _SQUARE_MAX)
    if bool(too_big.any()):
        raise ValueError(f"{name}: expected finite numbers of magnitude <= {_SQUARE_MAX:g} (their squares must "
                         f"stay finite), got {t.tolist()}")
    return t.expand(n) if t.ndim == 0 or t.shape[0] == 1 else t


class Model(nn.Module, abc.ABC):
    """A discrete-time system with unknown parameters, in augmented form s = (x, p).

    Contract (checked by :func:`torchbamdp.models.check_model`):

    * ``dynamics(s, u)`` maps s: (B, S) and u: (B, U) to the mean of the next augmented state (B, S),
      with the parameter block copied unchanged (parameters drift only through process noise).
    * ``observe(s, u)`` maps s: (B, S) and u: (B, U) to the noiseless observation (B, Z).
    * Both are pure, batch-row independent and differentiable by autograd: the EKF takes every Jacobian
      from autograd, so models need not write derivatives by hand (the optional closed form below is a
      speed hook, checked against autograd).
    * ``process_noise_cov()`` (S, S) is diag(process noise variance on x, parameter drift variance on p);
      ``measurement_noise_cov()`` (Z, Z) is diag(measurement noise variance).
    * ``param_lower``/``param_upper`` (P,) hold bounds (-inf/+inf where unbounded); ``u_max`` (U,) the action box.
    * ``param_form`` names the parameter coordinates (``"mass"``: the physical parameters; ``"inverse"``:
      1/m and 1/J where the dynamics are linear in them); ``params_from_physical``, ``physical_params``,
      ``prior_moments`` and ``drift_from_physical`` map between the physical parameters and the model's
      (the identity for models without forms).
    * ``reward(s, u)`` is the L1 or L2 reward of Sec. IV-D on a state (or belief) mean, (B,).
    * ``position_index``/``velocity_index`` (one per action) say which state each action moves; the
      position roll-out controller of the paper uses them.
    * ``constant_observation_jacobian = True`` declares that ``observe`` is affine in s with a constant
      matrix; the EKF then takes that Jacobian once from autograd and caches it (and, when it picks states,
      as the 1D H = [I, 0] does, the filters index instead of multiplying).
    * ``table_i_preset`` names the planner settings of Table I the model plans with (``"1d"`` or ``"planar"``:
      :func:`torchbamdp.planners.presets.preset_for`); ``None`` (a user's model that names none) gets the
      generic preset with a warning.
    * Optional: ``dynamics_and_jacobian(s, u)`` may return ``(dynamics(s, u) (B, S), d dynamics / ds (B, S, S))``
      computed in closed form; the default returns ``None`` and the EKF and IEKF take the Jacobian from
      autograd. A model writes it only where autograd's per-call overhead matters (the 1D double
      integrator, measured in docs/benchmarks.md); ``check_model`` compares it with autograd to 1e-12.

    Subclasses set the name tuples, ``dt`` and the reward weights, and call ``super().__init__``.
    All numeric fields are buffers, so ``model.to(device, dtype)`` moves them. Noise levels may be set to
    tensors with ``requires_grad=True`` to differentiate through the filter with respect to them.
    """

    state_names: ClassVar[tuple[str, ...]] = ()
    param_names: ClassVar[tuple[str, ...]] = ()
    action_names: ClassVar[tuple[str, ...]] = ()
    observation_names: ClassVar[tuple[str, ...]] = ()
    constant_observation_jacobian: ClassVar[bool] = False
    table_i_preset: ClassVar[str | None] = None
    param_form: str = "direct"

    # buffers (declared for type checkers)
    process_noise_std: Tensor  # (X,)
    measurement_noise_std: Tensor  # (Z,)
    param_drift_std: Tensor  # (P,)
    param_lower: Tensor  # (P,)
    param_upper: Tensor  # (P,)
    u_max: Tensor  # (U,)
    state_reward_weights: Tensor  # (X,)
    action_reward_weights: Tensor  # (U,)

    def __init__(self, *, dt: float, process_noise_std, measurement_noise_std, param_drift_std, param_lower,
                 u_max, state_reward_weights, action_reward_weights, position_index: Sequence[int],
                 velocity_index: Sequence[int], reward: str = "l1", dtype: torch.dtype = torch.float64,
                 state_names: Sequence[str] | None = None, param_names: Sequence[str] | None = None,
                 action_names: Sequence[str] | None = None, observation_names: Sequence[str] | None = None,
                 param_upper=math.inf) -> None:
        super().__init__()
        if state_names is not None:
            self.state_names = tuple(state_names)
        if param_names is not None:
            self.param_names = tuple(param_names)
        if action_names is not None:
            self.action_names = tuple(action_names)
        if observation_names is not None:
            self.observation_names = tuple(observation_names)
        if not (isinstance(dt, (int, float)) and dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt: expected a positive number, got {dt!r}")
        if reward not in REWARDS:
            raise ValueError(f"reward: expected one of {REWARDS}, got {reward!r}")
        self.dt = float(dt)
        self.reward_kind = reward
        X, P, U, Z = self.x_dim, self.p_dim, self.u_dim, self.z_dim
        self.register_buffer("process_noise_std", _as_vector("process_noise_std", process_noise_std, X, dtype))
        self.register_buffer("measurement_noise_std",
                             _as_vector("measurement_noise_std", measurement_noise_std, Z, dtype))
        self.register_buffer("param_drift_std", _as_vector("param_drift_std", param_drift_std, P, dtype))
        self.register_buffer("param_lower", _as_vector("param_lower", param_lower, P, dtype, nonneg=False,
                                                       finite="lower"))
        self.register_buffer("param_upper", _as_vector("param_upper", param_upper, P, dtype, nonneg=False,
                                                       finite="upper"))
        if bool((self.param_upper < self.param_lower).any()):
            raise ValueError(f"param_upper: expected >= param_lower {self.param_lower.tolist()}, "
                             f"got {self.param_upper.tolist()}")
        self.register_buffer("u_max", _as_vector("u_max", u_max, U, dtype))
        if bool((self.u_max <= 0).any()):
            raise ValueError(f"u_max: expected positive numbers, got {self.u_max.tolist()}")
        self.register_buffer("state_reward_weights",
                             _as_vector("state_reward_weights", state_reward_weights, X, dtype, nonneg=False))
        self.register_buffer("action_reward_weights",
                             _as_vector("action_reward_weights", action_reward_weights, U, dtype, nonneg=False))
        if len(position_index) != U or len(velocity_index) != U:
            raise ValueError(f"position_index/velocity_index: expected {U} state indices (one per action), "
                             f"got {list(position_index)} and {list(velocity_index)}")
        self.position_index = tuple(int(i) for i in position_index)
        self.velocity_index = tuple(int(i) for i in velocity_index)

    # ----- dimensions ---------------------------------------------------------------------------------
    @property
    def x_dim(self) -> int:
        return len(self.state_names)

    @property
    def p_dim(self) -> int:
        return len(self.param_names)

    @property
    def s_dim(self) -> int:
        return self.x_dim + self.p_dim

    @property
    def u_dim(self) -> int:
        return len(self.action_names)

    @property
    def z_dim(self) -> int:
        return len(self.observation_names)

    @property
    def physical_param_names(self) -> tuple[str, ...]:
        """Names of the physical parameters that :meth:`physical_params` reports (``param_names`` here)."""
        return self.param_names

    @property
    def augmented_names(self) -> tuple[str, ...]:
        return self.state_names + self.param_names

    @property
    def dtype(self) -> torch.dtype:
        return self.u_max.dtype

    @property
    def device(self) -> torch.device:
        return self.u_max.device

    # ----- the system ---------------------------------------------------------------------------------
    @abc.abstractmethod
    def dynamics(self, s: Tensor, u: Tensor) -> Tensor:
        """Mean of the next augmented state. s: (B, S), u: (B, U) -> (B, S)."""

    @abc.abstractmethod
    def observe(self, s: Tensor, u: Tensor) -> Tensor:
        """Noiseless observation. s: (B, S), u: (B, U) -> (B, Z)."""

    def process_noise_cov(self) -> Tensor:
        """(S, S): diag(process_noise_std**2, param_drift_std**2)."""
        return torch.diag(torch.cat([self.process_noise_std, self.param_drift_std]) ** 2)

    def measurement_noise_cov(self) -> Tensor:
        """(Z, Z): diag(measurement_noise_std**2)."""
        return torch.diag(self.measurement_noise_std ** 2)

    def dynamics_and_jacobian(self, s: Tensor, u: Tensor) -> tuple[Tensor, Tensor] | None:
        """Optional closed-form linearisation: ``(dynamics(s, u) (B, S), jacobian (B, S, S))`` with
        ``jacobian[b, i, j] = d dynamics(s, u)[b, i] / d s[b, j]``, differentiable like ``dynamics``; or
        ``None`` (the default): the filters then differentiate ``dynamics`` by autograd. s: (B, S), u: (B, U).
        ``check_model`` checks both outputs against ``dynamics`` and autograd (1e-12)."""
        return None

    def state_tensors(self) -> tuple[Tensor, ...]:
        """Every buffer and parameter of the model: what matrices derived from it depend on."""
        if not self._modules:  # no submodules (the models here): the module's own dicts, without the walk
            return tuple(t for t in self._buffers.values() if t is not None) + \
                tuple(t for t in self._parameters.values() if t is not None)
        return tuple(self.buffers()) + tuple(self.parameters())

    def cache_key(self) -> tuple | None:
        """A key that changes whenever a buffer or parameter is replaced or modified in place, for caching
        matrices derived from the model (noise factors, bounds); ``None`` while any of them requires grad,
        when nothing may be cached (the derived matrices must stay in the autograd graph)."""
        key = []
        for t in self.state_tensors():
            if t.requires_grad:
                return None
            key.append((id(t), t._version))
        return tuple(key)

    def split(self, s: Tensor) -> tuple[Tensor, Tensor]:
        """(B, S) -> x (B, X), p (B, P)."""
        return s[..., : self.x_dim], s[..., self.x_dim:]

    def clamp_params(self, s: Tensor) -> Tensor:
        """Hold the parameter block of s (B, S) inside its bounds."""
        x, p = self.split(s)
        return torch.cat([x, torch.minimum(torch.maximum(p, self.param_lower), self.param_upper)], dim=-1)

    # ----- physical parameters <-> the model's coordinates (identity here; see ``param_form``) ----------
    def params_from_physical(self, p: Tensor) -> Tensor:
        """Physical parameters (..., P), e.g. true masses, -> the model's parameter coordinates, held inside
        the bounds (the physical bounds map to the model's)."""
        return torch.minimum(torch.maximum(p, self.param_lower), self.param_upper)

    def physical_params(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor]:
        """The physical parameters' mean and std (B, P) reported for a belief mean (B, S), cov (B, S, S).

        Identity coordinates: the parameter block of the mean and its marginal stds. Inverse forms map by
        the first-order (delta-method) transform documented on the model.
        """
        x = self.x_dim
        return mean[..., x:], torch.diagonal(cov, dim1=-2, dim2=-1)[..., x:].clamp_min(0).sqrt()

    def prior_moments(self, mean: Tensor, std: Tensor) -> tuple[Tensor, Tensor]:
        """The initial belief's parameter mean (P,) and variance (P,) for a physical prior N(mean, std^2) (P,).

        Identity coordinates: (mean, std^2) unchanged (the filter's prior is the stated Gaussian).
        """
        return mean, std * std

    def drift_from_physical(self, drift_std: Tensor, at: Tensor) -> Tensor:
        """Parameter drift std (P,) in the model's coordinates for a physical drift std (P,) near the
        physical parameters ``at`` (P,) (the prior mean); the identity here."""
        return drift_std

    def reward(self, s: Tensor, u: Tensor) -> Tensor:
        """Reward R(s, u) of Sec. IV-D, (B,); s is (B, S) or (B, X), u is (B, U).

        ``l1``: sum_i w_i |x_i| + sum_j w_u,j |u_j|;  ``l2``: sum_i w_i x_i^2 + sum_j w_u,j u_j^2,
        with the (negative) weights ``state_reward_weights`` and ``action_reward_weights``.
        """
        x = s[..., : self.x_dim]
        if self.reward_kind == "l1":
            return (x.abs() * self.state_reward_weights).sum(-1) + (u.abs() * self.action_reward_weights).sum(-1)
        return (x * x * self.state_reward_weights).sum(-1) + (u * u * self.action_reward_weights).sum(-1)

    def config(self) -> dict:
        """Every setting of the model as plain data (written into logs)."""
        return {
            "class": type(self).__name__,
            "dt": self.dt,
            "reward": self.reward_kind,
            "state_names": list(self.state_names),
            "param_names": list(self.param_names),
            "action_names": list(self.action_names),
            "observation_names": list(self.observation_names),
            "process_noise_std": self.process_noise_std.tolist(),
            "measurement_noise_std": self.measurement_noise_std.tolist(),
            "param_drift_std": self.param_drift_std.tolist(),
            "param_lower": self.param_lower.tolist(),
            "param_upper": self.param_upper.tolist(),
            "param_form": self.param_form,
            "u_max": self.u_max.tolist(),
            "state_reward_weights": self.state_reward_weights.tolist(),
            "action_reward_weights": self.action_reward_weights.tolist(),
            **self.extra_config(),
        }

    def extra_config(self) -> dict:
        """Model-specific settings for :meth:`config`; subclasses extend."""
        return {}

    def extra_repr(self) -> str:
        return f"x_dim={self.x_dim}, p_dim={self.p_dim}, u_dim={self.u_dim}, z_dim={self.z_dim}, " \
               f"reward={self.reward_kind!r}"
