"""The paper's roll-out policy: a proportional(-derivative) position controller on the belief mean."""

from __future__ import annotations

import time

import torch
from torch import Tensor, nn

from ..belief import Belief
from ..models.base import Model
from .base import PlanResult

__all__ = ["PositionController"]


class PositionController(nn.Module):
    """u_j = clip(-K_p,j * p_hat_j - K_d,j * v_hat_j, -u_max_j, u_max_j) for every action j.

    ``p_hat_j`` and ``v_hat_j`` are the belief-mean entries ``model.position_index[j]`` and
    ``model.velocity_index[j]``. The gains are tensors (buffers, or pass tensors with ``requires_grad``) so
    they can be tuned by gradient. Satisfies the :class:`~torchbamdp.planners.Planner` protocol, so the
    roll-out policy can also be run alone as the controller.

    Args:
        model: the system.
        kp: position gain, one number or U numbers (paper: 4.0 in 1D, 8.0 planar).
        kd: velocity gain (default 0, as in the paper).
    """

    def __init__(self, model: Model, kp=4.0, kd=0.0) -> None:
        super().__init__()
        self.model = model
        u = model.u_dim
        kp_t = torch.as_tensor(kp, dtype=model.dtype).expand(u).clone() if not isinstance(kp, Tensor) else kp
        kd_t = torch.as_tensor(kd, dtype=model.dtype).expand(u).clone() if not isinstance(kd, Tensor) else kd
        for name, t in (("kp", kp_t), ("kd", kd_t)):
            if t.shape not in ((u,), ()) or not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name}: expected one or {u} finite gains, got {t.tolist()}")
        self.kp, self.kd = kp_t, kd_t
        self._pos = list(model.position_index)
        self._vel = list(model.velocity_index)

    def action(self, mean: Tensor) -> Tensor:
        """mean: (B, S) -> u: (B, U)."""
        u = -self.kp * mean[:, self._pos] - self.kd * mean[:, self._vel]
        lim = self.model.u_max
        return torch.maximum(torch.minimum(u, lim), -lim)

    def plan(self, belief: Belief, *, generator: torch.Generator | None = None,
             row_ids: Tensor | None = None) -> PlanResult:
        t0 = time.perf_counter()
        belief.validate(s_dim=self.model.s_dim)
        u = self.action(belief.mean)
        nan = torch.full((belief.batch_size,), float("nan"), dtype=u.dtype, device=u.device)
        return PlanResult(u, nan, {"plan_time_s": time.perf_counter() - t0})

    def config_dict(self) -> dict:
        return {"class": type(self).__name__, "kp": self.kp.tolist(), "kd": self.kd.tolist()}
