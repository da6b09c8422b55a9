"""A belief-space feedback policy: linear in the belief-mean error and in the parameter standard deviations."""

from __future__ import annotations


import torch
from torch import Tensor, nn

from ..models.base import Model
from .rollout import BeliefPolicy, saturate

__all__ = ["BeliefFeedbackPolicy"]


def _matrix(name: str, value, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    t = value.detach().to(dtype) if isinstance(value, Tensor) else torch.as_tensor(value, dtype=dtype)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: expected finite numbers")
    return t.clone()


class BeliefFeedbackPolicy(BeliefPolicy):
    """u = sat(K_x e + K_s sigma + sum_ij K_xs[:, i, j] e_i sigma_j), e = x_hat (the goal is x = 0).

    ``e`` (B, X) is the physical part of the belief mean and ``sigma`` (B, P) the standard deviations of the
    parameters (square roots of the covariance diagonal). The ``K_s sigma`` term can push the system while
    the parameters are uncertain (excitation that speeds up estimation) and vanishes once they are known;
    ``K_xs`` schedules the feedback gains on the uncertainty. ``sat`` is the clip at ``u_max`` in every run
    and the tanh surrogate when tuning (``smooth=True``, see :func:`~torchbamdp.planners.rollout.saturate`).

    Every entry is an unconstrained ``nn.Parameter``. The default start is the paper's position controller
    (K_x[j, position_index[j]] = -kp, K_x[j, velocity_index[j]] = -kd, K_s = K_xs = 0), so tuning starts from
    the roll-out policy and the untuned policy acts exactly like it. Satisfies the
    :class:`~torchbamdp.planners.Planner` protocol and can be the roll-out policy of
    :class:`~torchbamdp.planners.MCTSDPW`.

    Args:
        model: the system.
        state_gain: K_x (U, X); default from ``kp``/``kd``.
        std_gain: K_s (U, P); default 0.
        cross_gain: K_xs (U, X, P); default 0.
        kp, kd: the position controller the default ``state_gain`` reproduces (default: 4 in 1D, 8 planar;
            kd 0).
    """

    def __init__(self, model: Model, *, state_gain=None, std_gain=None, cross_gain=None, kp=None, kd=0.0) -> None:
        super().__init__()
        self.model = model
        U, X, P = model.u_dim, model.x_dim, model.p_dim
        if state_gain is None:
            kp = (8.0 if U > 1 else 4.0) if kp is None else kp
            kp_t = torch.as_tensor(kp, dtype=model.dtype).expand(U)
            kd_t = torch.as_tensor(kd, dtype=model.dtype).expand(U)
            state_gain = torch.zeros(U, X, dtype=model.dtype)
            for j in range(U):
                state_gain[j, model.position_index[j]] -= kp_t[j]
                state_gain[j, model.velocity_index[j]] -= kd_t[j]
        self.state_gain = nn.Parameter(_matrix("state_gain", state_gain, (U, X), model.dtype))  # (U, X)
        self.std_gain = nn.Parameter(_matrix("std_gain", torch.zeros(U, P) if std_gain is None else std_gain,
                                             (U, P), model.dtype))  # (U, P)
        self.cross_gain = nn.Parameter(_matrix("cross_gain", torch.zeros(U, X, P) if cross_gain is None
                                               else cross_gain, (U, X, P), model.dtype))  # (U, X, P)

    def action(self, mean: Tensor, cov: Tensor | None = None, *, smooth: bool = False) -> Tensor:
        """mean: (B, S), cov: (B, S, S) -> u: (B, U). ``cov=None`` treats the parameters as known."""
        X = self.model.x_dim
        e = mean[:, :X]
        u = e @ self.state_gain.T
        if cov is not None:
            var = torch.diagonal(cov, dim1=-2, dim2=-1)[:, X:]
            # sqrt has an infinite derivative at 0: a tiny floor keeps the gradient finite for exact beliefs
            sigma = torch.sqrt(var.clamp_min(0) + 1e-30)
            u = u + sigma @ self.std_gain.T + torch.einsum("bx,bp,uxp->bu", e, sigma, self.cross_gain)
        return saturate(u, self.model.u_max, smooth=smooth)

    def gains(self) -> dict:
        """The parameters as plain data (keyword arguments of the constructor)."""
        with torch.no_grad():
            return {"state_gain": self.state_gain.tolist(), "std_gain": self.std_gain.tolist(),
                    "cross_gain": self.cross_gain.tolist()}

    def config_dict(self) -> dict:
        return {"class": type(self).__name__, **self.gains()}
