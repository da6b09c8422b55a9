"""The iterated EKF: a Gauss-Newton measurement update on the EKF's autograd Jacobians."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .ekf import EKF, EKFConfig
from .gaussian import innovation
from .smallmat import mm

__all__ = ["IteratedEKF", "IEKFConfig"]


@dataclass(frozen=True)
class IEKFConfig(EKFConfig):
    """Settings of :class:`IteratedEKF`.

    Attributes:
        iterations: at most this many Gauss-Newton steps in each measurement update (default 5). 1 is the
            EKF's update exactly; each further step relinearises h at the latest estimate (one more
            autograd Jacobian of the observation). Models with ``constant_observation_jacobian`` (affine h)
            converge in one step, so they take the EKF's update whatever this is.
        tol: a row stops iterating when no entry of its estimate moved by more than
            tol * (1 + |entry|) in the last step (default 1e-9); its result is then frozen, so a row's
            answer does not depend on the other rows of the batch.
        bound_mode, min_measurement_var, validate: as for the EKF (:class:`EKFConfig`). Bounds act on the
            final estimate only.
    """

    iterations: int = 5
    tol: float = 1e-9

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"IEKFConfig.iterations: expected an integer >= 1, got {self.iterations!r}")
        if not (isinstance(self.tol, (int, float)) and self.tol >= 0):
            raise ValueError(f"IEKFConfig.tol: expected a number >= 0, got {self.tol!r}")


class IteratedEKF(EKF):
    """Iterated extended Kalman filter (Bell and Cathey 1993): the EKF's time update, and a measurement
    update that maximises the posterior by Gauss-Newton.

    With prior N(m, P), each step linearises h at the current iterate x_i (H_i from autograd) and sets
    x_{i+1} = m + K_i (o - h(x_i) - H_i (m - x_i)), K_i = P H_i^T (H_i P H_i^T + R)^-1, from x_0 = m. The
    covariance is the Joseph form with the last step's K and H. The innovation (residual, S,
    log-likelihood, NIS) is the predictive one at the prior mean, as the EKF's, so that log-likelihoods of
    the filters compare. Batched, pure and differentiable like the EKF.

    Args:
        model: the system.
        config: :class:`IEKFConfig`.
    """

    config_class = IEKFConfig

    def _update(self, mean: Tensor, cov: Tensor, u: Tensor, o: Tensor, *, innovation: bool = False):
        cfg = self.config
        m = self.model
        if cfg.iterations == 1 or m.constant_observation_jacobian:
            return super()._update(mean, cov, u, o, innovation=innovation)
        graph = self._needs_graph(mean, cov, u, o)
        R = self._noise()[1]
        x = mean
        done = torch.zeros(mean.shape[0], dtype=torch.bool, device=mean.device)
        K = Kt = H = inn = None
        for i in range(cfg.iterations):
            hx, Hi = self._obs_jacobian(x, u, graph)
            Ki, Kti, Si, Li, oki = self._gain(cov, Hi, R)
            if i == 0:
                inn = innovation and _innov(o - hx, Si, Li, oki)
            r = o - hx - mm(Hi, (mean - x).unsqueeze(-1)).squeeze(-1)
            xn = mean + mm(Ki, r.unsqueeze(-1)).squeeze(-1)
            if i == 0:
                K, Kt, H = Ki, Kti, Hi
            else:  # rows already converged keep their last step
                d = done.view(-1, 1, 1)
                K, Kt, H = torch.where(d, K, Ki), torch.where(d, Kt, Kti), torch.where(d, H, Hi)
                xn = torch.where(done.unsqueeze(1), x, xn)
            moved = ((xn - x).abs() > cfg.tol * (1 + x.abs())).any(1)
            done = done | ~moved | ~torch.isfinite(xn).all(1)
            x = xn
            if bool(done.all()):
                break
        new_cov = self._joseph(cov, K, Kt, H)
        x = self.apply_bounds(x, new_cov)
        return x, new_cov, (inn if innovation else None)


_innov = innovation
