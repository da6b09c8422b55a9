"""The extended Kalman filter of Sec. II-C on the augmented state, batched and differentiable."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .gaussian import BOUND_MODES, FilterConfig, GaussianFilter, Innovation, innovation, sym
from .jacobian import value_and_jacobian
from .smallmat import cholesky, mm, solve_lower, solve_upper_t

__all__ = ["EKF", "EKFConfig", "Innovation", "BOUND_MODES"]


@dataclass(frozen=True)
class EKFConfig(FilterConfig):
    """Settings of :class:`EKF`: those of every filter (:class:`~torchbamdp.filters.gaussian.FilterConfig`).

    Attributes:
        bound_mode: ``"project"`` (default), ``"clamp"`` (the paper) or ``"none"``; see ``FilterConfig``.
        min_measurement_var: floor on the diagonal of R in the update (default 1e-9).
        validate: check and promote the inputs of the public methods (default True).
    """


class EKF(GaussianFilter):
    """Extended Kalman filter over s = (x, p) for a :class:`~torchbamdp.models.Model`.

    Pure: ``predict``, ``update`` and ``step`` return new beliefs and store nothing. Jacobians come from
    autograd (:func:`~torchbamdp.filters.jacobian.value_and_jacobian`). The update uses linear solves
    (no inverse), the Joseph form (I - KH) P (I - KH)^T + K R K^T, and symmetrises every covariance.
    Everything is differentiable: with respect to the belief, the action, the observation and the model's
    noise levels.

    Args:
        model: the system.
        config: :class:`EKFConfig`.
    """

    config_class = EKFConfig

    # ----- unchecked internals (used by the planners) ------------------------------------------------
    def _predict(self, mean: Tensor, cov: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        m = self.model
        graph = self._needs_graph(mean, cov, u)
        fm, F = value_and_jacobian(m.dynamics, mean, u, m.s_dim, create_graph=graph)
        cov = sym(mm(mm(F, cov), F.transpose(-1, -2)) + self._noise()[0])
        return fm, cov

    def _obs_jacobian(self, mean: Tensor, u: Tensor, graph: bool) -> tuple[Tensor, Tensor]:
        m = self.model
        if m.constant_observation_jacobian and not graph:
            self._noise()  # validates the caches against the model's current tensors
            key = (mean.dtype, mean.device)
            H = self._H_cache.get(key)
            if H is None:
                _, H1 = value_and_jacobian(m.observe, mean[:1], u[:1], m.z_dim)
                H = self._H_cache[key] = H1[0]
            return m.observe(mean, u), H.expand(mean.shape[0], -1, -1)
        return value_and_jacobian(m.observe, mean, u, m.z_dim, create_graph=graph)

    def _gain(self, cov: Tensor, H: Tensor, R: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """(K (B, S, Z), K^T, S (B, Z, Z), L, ok) for the linearisation H (B, Z, S) at covariance cov (B, S, S);
        L L^T = S (Cholesky), ok (B,) False where S is not positive definite (that row's K is NaN, never an
        exception for the batch)."""
        PHt = mm(cov, H.transpose(-1, -2))  # (B, S, Z)
        S = sym(mm(H, PHt) + R)  # (B, Z, Z)
        L, ok = cholesky(S)
        Kt = solve_upper_t(L, solve_lower(L, PHt.transpose(-1, -2)))  # (B, Z, S): K^T = S^-1 H P
        if not bool(ok.all()):  # S not PD to rounding (a huge P, R ~ 0): the gain by LU in those rows, as
            # before (the Joseph form keeps the covariance PSD for any gain); their innovation stays NaN
            Klu, _ = torch.linalg.solve_ex(S, PHt.transpose(-1, -2))
            Kt = torch.where(ok.view(-1, 1, 1), Kt, Klu)
        return Kt.transpose(-1, -2), Kt, S, L, ok

    def _joseph(self, cov: Tensor, K: Tensor, Kt: Tensor, H: Tensor) -> Tensor:
        """(I - KH) P (I - KH)^T + K R K^T, symmetrised."""
        _, R, rdiag, _, _ = self._noise()
        eye = torch.eye(cov.shape[1], dtype=cov.dtype, device=cov.device)
        IKH = eye - mm(K, H)
        KRKt = mm(K * rdiag, Kt) if rdiag is not None else mm(mm(K, R), Kt)
        return sym(mm(mm(IKH, cov), IKH.transpose(-1, -2)) + KRKt)

    def _update(self, mean: Tensor, cov: Tensor, u: Tensor, o: Tensor, *, innovation: bool = False):
        graph = self._needs_graph(mean, cov, u, o)
        hm, H = self._obs_jacobian(mean, u, graph)
        R = self._noise()[1]
        y = o - hm  # (B, Z)
        K, Kt, S, L, ok = self._gain(cov, H, R)
        new_mean = mean + mm(K, y.unsqueeze(-1)).squeeze(-1)
        new_cov = self._joseph(cov, K, Kt, H)
        new_mean = self.apply_bounds(new_mean, new_cov)
        return new_mean, new_cov, (_innovation(y, S, L, ok) if innovation else None)


_innovation = innovation
