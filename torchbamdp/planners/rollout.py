"""The paper's roll-out policy: a proportional(-derivative) position controller on the belief mean."""

from __future__ import annotations

import time

import torch
from torch import Tensor, nn

from ..belief import Belief
from ..models.base import Model
from .base import PlanResult

__all__ = ["BeliefPolicy", "PositionController", "saturate"]


def saturate(u: Tensor, u_max: Tensor, *, smooth: bool = False) -> Tensor:
    """Bring u (B, U) into the box [-u_max, u_max]: the clip (``smooth=False``, what every run applies) or the
    surrogate u_max * tanh(u / u_max) (``smooth=True``, for tuning only: it passes gradient where the clip
    passes none, and equals the clip to first order near u = 0)."""
    if smooth:
        return u_max * torch.tanh(u / u_max)
    return torch.maximum(torch.minimum(u, u_max), -u_max)


def _gain_tensor(name: str, value, u: int, dtype: torch.dtype) -> Tensor:
    t = value.detach().to(dtype) if isinstance(value, Tensor) else torch.as_tensor(value, dtype=dtype)
    if t.ndim > 1 or (t.ndim == 1 and t.shape[0] not in (1, u)):
        raise ValueError(f"{name}: expected one or {u} gains, got shape {tuple(t.shape)}")
    t = t.expand(u).clone()
    if not bool(torch.isfinite(t).all()) or bool((t < 0).any()):
        raise ValueError(f"{name}: expected one or {u} finite gains >= 0, got {t.tolist()}")
    return t


class BeliefPolicy(nn.Module):
    """A tunable policy on beliefs that is also a :class:`~torchbamdp.planners.Planner`.

    Contract for subclasses: ``self.model`` (the :class:`~torchbamdp.models.Model`) and ``action(mean (B, S),
    cov (B, S, S) | None = None, *, smooth=False) -> (B, U)``, differentiable in the module's parameters
    (``smooth``: the tanh surrogate of the saturation, for tuning only). This base class gives ``forward`` (=
    ``action``, so ``torch.func.functional_call`` can swap the parameters) and ``plan`` (the action of the
    validated belief, no gradient, value NaN).
    """

    def forward(self, mean: Tensor, cov: Tensor | None = None, *, smooth: bool = False) -> Tensor:
        """Same as :meth:`action` (so ``torch.func.functional_call`` can swap the parameters)."""
        return self.action(mean, cov, smooth=smooth)

    def plan(self, belief: Belief, *, generator: torch.Generator | None = None,
             row_ids: Tensor | None = None) -> PlanResult:
        t0 = time.perf_counter()
        belief.validate(s_dim=self.model.s_dim)
        with torch.no_grad():
            u = self.action(belief.mean, belief.cov)
        nan = torch.full((belief.batch_size,), float("nan"), dtype=u.dtype, device=u.device)
        return PlanResult(u, nan, {"plan_time_s": time.perf_counter() - t0})



class PositionController(BeliefPolicy):
    """u_j = clip(-K_p,j * p_hat_j - K_d,j * v_hat_j, -u_max_j, u_max_j) for every action j.

    ``p_hat_j`` and ``v_hat_j`` are the belief-mean entries ``model.position_index[j]`` and
    ``model.velocity_index[j]``. Satisfies the :class:`~torchbamdp.planners.Planner` protocol, so the
    roll-out policy can also be run alone as the controller, and is the roll-out policy of
    :class:`~torchbamdp.planners.MCTSDPW` (``rollout_policy=``).

    Tunable: the gains are positive by construction, K = K_0 * exp(theta) with the ``nn.Parameter``\\ s
    ``log_kp_ratio`` and ``log_kd_ratio`` (U,) starting at 0, so the initial gains are reproduced exactly and no
    optimiser step can make a gain negative. A gain that starts at exactly 0 stays 0 (it is switched off: its
    gradient is 0 too); start from a small positive value to tune it.

    Args:
        model: the system.
        kp: position gain, one number or U numbers >= 0 (paper: 4.0 in 1D, 8.0 planar).
        kd: velocity gain >= 0 (default 0, as in the paper).
    """

    def __init__(self, model: Model, kp=4.0, kd=0.0) -> None:
        super().__init__()
        self.model = model
        u = model.u_dim
        self.register_buffer("kp0", _gain_tensor("kp", kp, u, model.dtype))
        self.register_buffer("kd0", _gain_tensor("kd", kd, u, model.dtype))
        self.log_kp_ratio = nn.Parameter(torch.zeros(u, dtype=model.dtype))
        self.log_kd_ratio = nn.Parameter(torch.zeros(u, dtype=model.dtype))
        self._pos = list(model.position_index)
        self._vel = list(model.velocity_index)

    @property
    def kp(self) -> Tensor:
        """(U,) the position gains K_p0 * exp(log_kp_ratio)."""
        return self.kp0 * torch.exp(self.log_kp_ratio)

    @property
    def kd(self) -> Tensor:
        """(U,) the velocity gains K_d0 * exp(log_kd_ratio)."""
        return self.kd0 * torch.exp(self.log_kd_ratio)

    def _gains(self) -> tuple[Tensor, Tensor]:
        if not torch.is_grad_enabled() or not self.log_kp_ratio.requires_grad:
            if bool((self.log_kp_ratio == 0).all()) and bool((self.log_kd_ratio == 0).all()):
                return self.kp0, self.kd0  # the exact initial gains, no exp on the planners' hot path
        return self.kp, self.kd

    def action(self, mean: Tensor, cov: Tensor | None = None, *, smooth: bool = False) -> Tensor:
        """mean: (B, S) (cov (B, S, S) is accepted and unused) -> u: (B, U); ``smooth`` uses the tanh
        surrogate of the saturation (tuning only, see :func:`saturate`)."""
        kp, kd = self._gains()
        u = -kp * mean[:, self._pos] - kd * mean[:, self._vel]
        return saturate(u, self.model.u_max, smooth=smooth)

    def gains(self) -> dict:
        """The gains as plain data: ``{"kp": [...], "kd": [...]}`` (what ``PositionController(model, **g)``
        takes back)."""
        with torch.no_grad():
            return {"kp": self.kp.tolist(), "kd": self.kd.tolist()}

    def config_dict(self) -> dict:
        return {"class": type(self).__name__, **self.gains()}
