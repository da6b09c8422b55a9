"""The extended Kalman filter of Sec. II-C on the augmented state, batched and differentiable.

Jacobians by autograd or the model's closed form (:mod:`.jacobian`); one Cholesky of S per update gives the gain,
the NIS and the log-likelihood (an S that is not PD to rounding takes the gain by LU); the covariance update is
the Joseph form. An observation that picks states (H = I[sel]) takes :meth:`EKF._update_selected`, whose
indexing is bit-identical to the products with H; a few rows take :mod:`._few_rows`' predict and Joseph update."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .gaussian import BOUND_MODES, FilterConfig, GaussianFilter, Innovation, _c64, innovation
from .jacobian import dynamics_and_jacobian, value_and_jacobian
from .smallmat import _eye, cho_solve, cholesky_all, mm, sym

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
        noise, graph, _ = self._prepare(mean, cov, u)
        fm, F = dynamics_and_jacobian(self.model, mean, u, create_graph=graph)
        kern = self._few(mean, graph)
        if kern is not None and not (fm.requires_grad or F.requires_grad):  # F P F^T + Q in a compiled loop
            P_out = np.empty(tuple(cov.shape))
            if kern.ekf_predict(_c64(F), _c64(cov), self._few_consts(noise)[0], P_out):
                return fm, torch.from_numpy(P_out)  # else a value that is not finite: the torch path's pattern
        return fm, sym(mm(mm(F, cov), F.transpose(-1, -2)) + noise[0])

    def _obs_jacobian(self, mean: Tensor, u: Tensor, graph: bool) -> tuple[Tensor, Tensor]:
        m = self.model
        if m.constant_observation_jacobian and not graph:
            hit = self._selection(mean, u, self._prepare()[2])
            if hit is not None:
                return m.observe(mean, u), hit[0].expand(mean.shape[0], -1, -1)
        return value_and_jacobian(m.observe, mean, u, m.z_dim, create_graph=graph)

    def _gain(self, cov: Tensor, H: Tensor, R: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """(K (B, S, Z), K^T, S (B, Z, Z), L, ok) for the linearisation H (B, Z, S) at covariance cov (B, S, S);
        L L^T = S (Cholesky), ok (B,) False where S is not positive definite (that row's K is NaN, never an
        exception for the batch)."""
        PHt = mm(cov, H.transpose(-1, -2))  # (B, S, Z)
        S = sym(mm(H, PHt) + R)  # (B, Z, Z)
        K, Kt, L, ok, _ = _gain_from(PHt, S)
        return K, Kt, S, L, ok

    def _joseph(self, cov: Tensor, K: Tensor, Kt: Tensor, H: Tensor | None, noise: tuple | None = None, *,
                IKH: Tensor | None = None) -> Tensor:
        """(I - KH) P (I - KH)^T + K R K^T, symmetrised (``IKH``: I - KH when the caller has it)."""
        _, R, rdiag, _, _ = noise if noise is not None else self._noise()
        if IKH is None:
            IKH = torch.eye(cov.shape[1], dtype=cov.dtype, device=cov.device) - mm(K, H)
        KRKt = mm(K * rdiag, Kt) if rdiag is not None else mm(mm(K, R), Kt)
        return sym(mm(mm(IKH, cov), IKH.transpose(-1, -2)) + KRKt)

    def _update(self, mean: Tensor, cov: Tensor, u: Tensor, o: Tensor, *, innovation: bool = False):
        noise, graph, cacheable = self._prepare(mean, cov, u, o)
        hit = self._selection(mean, u, cacheable)
        if hit is not None and hit[1] is not None:
            return self._update_selected(mean, cov, u, o, hit[1], noise, innovation, graph)
        m = self.model
        if hit is not None and not graph:
            hm, H = m.observe(mean, u), hit[0].expand(mean.shape[0], -1, -1)
        else:
            hm, H = value_and_jacobian(m.observe, mean, u, m.z_dim, create_graph=graph)
        R = noise[1]
        y = o - hm  # (B, Z)
        K, Kt, S, L, ok = self._gain(cov, H, R)
        new_mean = mean + mm(K, y.unsqueeze(-1)).squeeze(-1)
        new_cov = self._joseph(cov, K, Kt, H, noise)
        new_mean = self.apply_bounds(new_mean, new_cov, noise)
        return new_mean, new_cov, (_innovation(y, S, L, ok) if innovation else None)

    def _update_selected(self, mean: Tensor, cov: Tensor, u: Tensor, o: Tensor, sel, noise: tuple,
                         innovation: bool, graph: bool = True):
        """The update for an observation Jacobian that picks states (H = I[sel]): the products with H become
        indexing (P H^T = P[:, sel], H P H^T = P[sel, sel], K H = K placed in the columns sel), exact, so the
        result has the bits of the general update (the Joseph form's own products are kept). A few rows
        without a graph (``GaussianFilter._few``) run the same formulas in compiled loops, equal to rounding."""
        y = o - self.model.observe(mean, u)  # (B, Z)
        kern = self._few(mean, graph or y.requires_grad)
        if kern is not None:
            hit = self._update_selected_few(kern, mean, cov, y, sel, noise, innovation)
            if hit is not None:
                return hit
        PHt = cov[:, :, sel]  # (B, S, Z)
        S = sym(PHt[:, sel, :] + noise[1])  # (B, Z, Z) H P H^T + R
        K, Kt, L, ok, all_ok = _gain_from(PHt, S)
        new_mean = mean + mm(K, y.unsqueeze(-1)).squeeze(-1)
        b, n = cov.shape[0], cov.shape[1]
        IKH = _eye(n, cov).expand(b, n, n).clone()
        IKH[:, :, sel] -= K  # I - K H
        new_cov = self._joseph(cov, K, Kt, None, noise, IKH=IKH)
        new_mean = self.apply_bounds(new_mean, new_cov, noise)
        return new_mean, new_cov, (_innovation(y, S, L, ok, all_ok=all_ok) if innovation else None)

    def _update_selected_few(self, kern, mean: Tensor, cov: Tensor, y: Tensor, sel, noise: tuple, innovation: bool):
        """:meth:`_update_selected` in :mod:`._few_rows`'s loops for a few rows without a graph; None (a row's S
        does not factor: the torch path's LU gain; a value that is not finite) hands the call back."""
        consts = self._few_consts(noise)
        mn, cv, yn = _c64(mean), _c64(cov), _c64(y)
        b, n = mn.shape
        nz = yn.shape[1]
        cols = self._sel_np(sel)
        S, Ct = np.empty((b, nz, nz)), np.empty((b, nz, n))
        kern.gather_selected(cv, cols, consts[1], S, Ct)
        m_out, P_out, nis, ll = np.empty_like(mn), np.empty_like(cv), np.empty(b), np.empty(b)
        if not kern.kalman_joseph(mn, cv, yn, cols, S, consts[1], consts[2], consts[3], consts[4], consts[5],
                                  m_out, P_out, nis, ll):
            return None
        inn = None
        if innovation:
            inn = Innovation(y, torch.from_numpy(S), torch.from_numpy(ll), torch.from_numpy(nis))
        return torch.from_numpy(m_out), torch.from_numpy(P_out), inn


def _gain_from(PHt: Tensor, S: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, bool]:
    """(K (B, S, Z), K^T, L, ok (B,), all ok) from P H^T (B, S, Z) and S (B, Z, Z): K^T = S^-1 (P H^T)^T by
    two triangular solves on the Cholesky factor L of S; rows whose S is not PD to rounding (a huge P, R ~ 0)
    take the gain by LU (the Joseph form keeps the covariance PSD for any gain; their innovation stays NaN)."""
    L, ok, all_ok = cholesky_all(S)
    Kt = cho_solve(L, PHt.transpose(-1, -2))  # (B, Z, S)
    if not all_ok:
        Klu, _ = torch.linalg.solve_ex(S, PHt.transpose(-1, -2))
        Kt = torch.where(ok.view(-1, 1, 1), Kt, Klu)
    return Kt.transpose(-1, -2), Kt, L, ok, all_ok


_innovation = innovation
