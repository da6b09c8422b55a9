"""The unscented Kalman filter with Merwe's scaled sigma points, batched and differentiable.

The points are redrawn in each update; points and weighted moments are products with constant matrices. An
observation that picks unclamped states takes the Kalman update (the points' moments are exact there). A few rows
take :mod:`._few_rows`' points, moments and update, with the model evaluated at all points in one torch call
(:meth:`UKF._at_points`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..models.base import Model
from .gaussian import FilterConfig, GaussianFilter, Innovation, _c64, _few_cpu_rows, innovation
from .smallmat import cholesky, cholesky_all, eig_root, solve_lower, solve_upper_t, sym

__all__ = ["UKF", "UKFConfig", "merwe_weights", "sigma_points"]


@dataclass(frozen=True)
class UKFConfig(FilterConfig):
    """Settings of :class:`UKF`: Merwe's scaled sigma points (van der Merwe 2004), lambda = alpha^2 (n + kappa) - n.

    The 2n + 1 points are m and m +- sqrt(n + lambda) L_i (L_i the columns of the Cholesky factor of P),
    with weights Wm_0 = lambda / (n + lambda), Wc_0 = Wm_0 + 1 - alpha^2 + beta, Wm_i = Wc_i = 1 / (2 (n + lambda)).

    Attributes:
        alpha: spread of the points, alpha sqrt(n + kappa) standard deviations from the mean (default 1.0:
            sqrt(n) std, the points sample the nonlinearity across the prior, e.g. 1/m over the mass
            prior; small alpha (1e-3) puts them close to the mean, where the UKF behaves like a
            derivative-free EKF with a second-order mean correction, and makes Wm_0 and Wc_0 large and negative).
        beta: prior knowledge of the distribution's kurtosis in Wc_0; 2 is optimal for a Gaussian (default).
        kappa: secondary scaling (default 0); n + kappa > 0 is required.
        bound_mode, min_measurement_var, validate: as for every filter (``FilterConfig``). Besides the
            bound handling of the updated mean, the dynamics and observation are evaluated at sigma points
            whose bounded parameters are held inside their bounds (unless ``bound_mode="none"``) (as the true system and G hold theirs);
            the parameter entries of the propagated points keep their unclamped values.
    """

    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("alpha", "beta", "kappa"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"UKFConfig.{name}: expected a finite number, got {v!r}")
        if self.alpha <= 0:
            raise ValueError(f"UKFConfig.alpha: expected a number > 0, got {self.alpha!r}")


def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[float, list[float], list[float]]:
    """(c = n + lambda, Wm (2n+1,), Wc (2n+1,)) of Merwe's scaled sigma points."""
    lam = alpha * alpha * (n + kappa) - n
    c = n + lam
    if not c > 0:
        raise ValueError(f"UKFConfig: n + lambda = alpha^2 (n + kappa) must be > 0, got {c} for n = {n}")
    w = 0.5 / c
    wm = [lam / c] + [w] * (2 * n)
    wc = [lam / c + 1 - alpha * alpha + beta] + [w] * (2 * n)
    return c, wm, wc


def _sqrt_psd(cov: Tensor) -> Tensor:
    """(B, n, n) PSD -> a lower factor L, L L^T = cov: Cholesky; rows that fail (singular, e.g. a state
    known exactly) retry with a jitter of 1e-12 times their largest variance, then an eigenvalue square root."""
    L, ok, all_ok = cholesky_all(cov)
    if all_ok:
        return L
    bad = ~ok
    n = cov.shape[-1]
    eye = torch.eye(n, dtype=cov.dtype, device=cov.device)
    scale = torch.diagonal(cov, dim1=-2, dim2=-1).amax(-1).clamp_min(1e-300)
    L2, ok2 = cholesky(cov + (1e-12 * scale)[:, None, None] * eye)
    L = torch.where(bad.view(-1, 1, 1), L2, L)
    bad = bad & ~ok2
    if bool(bad.any()):  # only the rows still failing; a non-finite (diverged) row gets NaN points
        rows = bad.nonzero().squeeze(1)
        L = L.index_put((rows,), eig_root(sym(cov[rows])))  # NaN only for the rows eigh cannot factor
    return L


def sigma_points(mean: Tensor, cov: Tensor, c: float) -> Tensor:
    """(B, 2n+1, n) points mean, mean + sqrt(c) L_i, mean - sqrt(c) L_i (L_i the columns of chol(cov)).

    The points are linear in (mean, L): one product of the rows [mean, vec L] (B, n + n^2) with a constant
    (n + n^2, (2n+1) n) matrix (broadcast additions over the tiny trailing dimensions are slow on CPU)."""
    b, n = mean.shape
    L = _sqrt_psd(cov)
    key = (n, float(c), mean.dtype, mean.device)
    G = _SIGMA.get(key)
    if G is None:
        if len(_SIGMA) > 64:
            _SIGMA.clear()
        k = 2 * n + 1
        G = torch.zeros(n + n * n, k * n, dtype=mean.dtype, device=mean.device)
        sc = math.sqrt(c)
        for j in range(n):
            G[j, j::n] = 1.0  # coordinate j of every point starts at mean_j
        for r in range(n):
            for i in range(n):  # L[r, i]: coordinate r of the points 1 + i (+) and 1 + n + i (-)
                G[n + r * n + i, (1 + i) * n + r] = sc
                G[n + r * n + i, (1 + n + i) * n + r] = -sc
        _SIGMA[key] = G
    return (torch.cat([mean, L.reshape(b, n * n)], 1) @ G).view(b, 2 * n + 1, n)


_SIGMA: dict = {}


class UKF(GaussianFilter):
    """Unscented Kalman filter over s = (x, p) for a :class:`~torchbamdp.models.Model`, B beliefs at once.

    Time update: sigma points of N(m, P) through the dynamics, m' = sum Wm_k f(X_k),
    P' = sum Wc_k (f(X_k) - m')(f(X_k) - m')^T + Q. Measurement update: sigma points of the belief handed
    in (the predicted one in ``step``) through the observation, z = sum Wm_k h(X_k),
    S = sum Wc_k (h(X_k) - z)(...)^T + R, C = sum Wc_k (X_k - m)(h(X_k) - z)^T, K = C S^-1,
    m' = m + K (o - z), P' = P - K S K^T (symmetrised). When the model declares a constant observation
    Jacobian that picks states (the 1D (v, p)) none of which is a clamped parameter, the points' sums are
    exactly z = H m, S = H P H^T + R, C = P H^T, and the update takes them so (the Kalman update; equal to the
    sums over the points to rounding, tests/test_filter_fast_paths.py).

    Sigma-point convention: the update draws fresh sigma points from the belief it is given, because the
    :class:`~torchbamdp.filters.Filter` protocol passes only a Gaussian between ``predict`` and
    ``update``. (filterpy's ``UnscentedKalmanFilter.update`` instead reuses the propagated points of its
    last ``predict``, which carry no Q; the two agree for linear dynamics or Q = 0.) Needs no Jacobian, so
    models that are not differentiable everywhere work too; differentiable like the EKF (gradcheck).

    Args:
        model: the system.
        config: :class:`UKFConfig`.
    """

    config_class = UKFConfig

    def __init__(self, model: Model, config: UKFConfig | None = None) -> None:
        super().__init__(model, config)
        cfg = self.config
        n = model.s_dim
        c, wm, wc = merwe_weights(n, cfg.alpha, cfg.beta, cfg.kappa)
        self._c = c
        self._wm_list, self._wc_list = wm, wc
        self._w_cache: dict = {}

    def weights(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """(Wm (2S+1,), Wc (2S+1,)) as tensors of ``like``'s dtype and device."""
        key = (like.dtype, like.device)
        w = self._w_cache.get(key)
        if w is None:
            w = self._w_cache[key] = (torch.tensor(self._wm_list, dtype=like.dtype, device=like.device),
                                      torch.tensor(self._wc_list, dtype=like.dtype, device=like.device))
        return w

    def _mats(self, n: int, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Constant matrices of the weighted sums over the K = 2S + 1 points of an n-vector, rows (B, K n):
        (Wm kron I_n (K n, n): the weighted mean, the tiling (n, K n) of a mean over the K points,
        Wc repeated (K n,)), cached per n, dtype and device. As products of the rows with constant matrices
        these are single GEMMs (broadcasting over the tiny trailing dimensions is slow on CPU)."""
        key = (n, like.dtype, like.device)
        hit = self._w_cache.get(key)
        if hit is None:
            wm, wc = self.weights(like)
            eye = torch.eye(n, dtype=like.dtype, device=like.device)
            hit = self._w_cache[key] = (torch.kron(wm.view(-1, 1), eye), eye.repeat(1, wm.shape[0]),
                                        wc.repeat_interleave(n))
        return hit

    def _deviation_mat(self, n: int, like: Tensor) -> Tensor:
        """(K n, K n) D with rows @ D = sqrt(Wc_k) (y_k - sum_j Wm_j y_j) at every point: (I - (Wm kron I_n)
        tiling) scaled by sqrt(Wc), one GEMM instead of the mean's tiling, a subtraction and a scaling (three
        fewer tensor calls per moment: what a B = 1 step pays for); cached like :meth:`_mats`. For
        non-negative weights only (:meth:`_mean_cov`)."""
        key = ("dev", n, like.dtype, like.device)
        hit = self._w_cache.get(key)
        if hit is None:
            wmat, tile, _ = self._mats(n, like)
            D = torch.eye(wmat.shape[0], dtype=like.dtype, device=like.device) - wmat @ tile
            hit = self._w_cache[key] = D * self._sqrt_wc(n, like)
        return hit

    def _moments(self, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(mean sum_k Wm_k y_k (B, n), deviations y_k - mean (B, K, n), Wc-weighted deviations (B, K, n)) of
        y (B, K, n)."""
        b, k, n = y.shape
        wmat, tile, wcr = self._mats(n, y)
        flat = y.reshape(b, k * n)
        mean = flat @ wmat
        d = (mean @ tile).neg_().add_(flat)  # flat - mean at every point, in the product's own buffer
        return mean, d.view(b, k, n), (d * wcr).view(b, k, n)

    def _mean_cov(self, y: Tensor) -> tuple[Tensor, Tensor]:
        """(sum_k Wm_k y_k (B, n), sum_k Wc_k d_k d_k^T (B, n, n)) of y (B, K, n): with every Wm_k, Wc_k >= 0 (the
        default points, alpha >= 1) as (sqrt(Wc) d)^T (sqrt(Wc) d), the scaled deviations one GEMM
        (:meth:`_deviation_mat`); otherwise by :meth:`_moments` (large negative weights, small alpha: the
        deviations from one computed mean share its rounding, which the weighted sum cancels; a GEMM's
        per-point rounding would be amplified by the weights)."""
        if min(self._wc_list) < 0 or min(self._wm_list) < 0:
            m, d, dw = self._moments(y)
            return m, dw.transpose(1, 2) @ d
        b, k, n = y.shape
        flat = y.reshape(b, k * n)
        d = (flat @ self._deviation_mat(n, y)).view(b, k, n)  # sqrt(Wc_k) (y_k - mean)
        return flat @ self._mats(n, y)[0], d.transpose(1, 2) @ d

    def _sqrt_wc(self, n: int, like: Tensor) -> Tensor:
        key = ("sqrt", n, like.dtype, like.device)
        hit = self._w_cache.get(key)
        if hit is None:
            hit = self._w_cache[key] = self._mats(n, like)[2].sqrt()
        return hit

    def _through(self, fn, pts: Tensor, u: Tensor, keep_params: bool) -> Tensor:
        """fn at every sigma point (B, K, S) with the action of its row: (B, K, out). With ``keep_params``
        (the predict) the points are the caller's own and may be clamped in place."""
        b, k, s = pts.shape
        flat = pts.reshape(b * k, s)
        m = self.model
        x = m.x_dim
        u_k = u.expand(k, u.shape[1]) if b == 1 else u.repeat_interleave(k, 0)  # each point with its row's action
        clamp = bool(self._bounded) and self.config.bound_mode != "none"
        few = clamp and _few_cpu_rows(pts) and not flat.requires_grad
        if few:  # clamp only when some point is outside: for a few CPU rows the test in numpy (NaN: clamped)
            p = flat.numpy()[:, x:]
            lo, hi = self._bounds_numpy()
            clamp = not ((p >= lo) & (p <= hi)).all()
            if clamp and keep_params:
                # the predict's own points, no graph: clamp and restore the parameter columns in numpy on the
                # points' memory (~1 us per numpy call against 2-4 us per tensor call)
                saved = p.copy()
                np.minimum(np.maximum(p, lo, out=p), hi, out=p)  # NaN stays NaN, as torch.maximum / minimum
                out = fn(flat, u_k)
                if out.requires_grad:  # a model tensor requires grad: keep the graph
                    out = torch.cat([out[:, :x], torch.from_numpy(saved)], dim=-1)
                else:
                    out.numpy()[:, x:] = saved  # the parameters themselves are carried unclamped
                return out.reshape(b, k, -1)
        if clamp:
            sub = flat[:, x:]
            held = torch.minimum(torch.maximum(sub, m.param_lower), m.param_upper)  # as clamp_state
            if not few:  # the same test in torch
                clamp = not torch.equal(held, sub)
        in_place = clamp and keep_params and not (torch.is_grad_enabled() and flat.requires_grad)
        if in_place:  # the predict's own points, no graph: clamp them where they are, keep the originals
            arg, sub = flat, sub.clone()
            arg[:, x:] = held
        else:
            arg = torch.cat([flat[:, :x], held], -1) if clamp else flat
        out = fn(arg, u_k)
        if keep_params and clamp:  # the parameters themselves are carried unclamped
            if out.requires_grad:
                out = torch.cat([out[:, :x], sub], dim=-1)
            else:  # no graph to keep: overwrite in place (out is this call's own, or arg itself)
                out[:, x:] = sub
        return out.reshape(b, k, -1)

    def _predict(self, mean: Tensor, cov: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        noise, graph, _ = self._prepare(mean, cov, u)
        kern = self._few(mean, graph)
        if kern is not None:
            hit = self._predict_few(kern, mean, cov, u, noise)
            if hit is not None:
                return hit
        Q = noise[0]
        pts = sigma_points(mean, cov, self._c)
        y = self._through(self.model.dynamics, pts, u, keep_params=True)  # (B, K, S)
        m, P = self._mean_cov(y)
        return m, sym(P + Q)

    def _update(self, mean: Tensor, cov: Tensor, u: Tensor, o: Tensor, *, innovation: bool = False):
        noise, graph, cacheable = self._prepare(mean, cov, u, o)
        sel = self._linear_selection(mean, u, cacheable)
        kern = self._few(mean, graph)
        if kern is not None:
            hit = self._update_few(kern, mean, cov, u, o, noise, sel, innovation)
            if hit is not None:
                return hit
        R = noise[1]
        if sel is not None:
            # h picks states that are never clamped: the sigma points reproduce the Gaussian's first two
            # moments exactly, so z = H m, S = H P H^T + R and C = P H^T (equal to the points' sums to
            # rounding): the update is the Kalman filter's, no points needed
            y = o - self.model.observe(mean, u)
            Ct = cov[:, sel, :]  # (B, Z, S): C^T = H P
            S = sym(Ct[:, :, sel] + R)
        else:
            pts = sigma_points(mean, cov, self._c)
            zs = self._through(self.model.observe, pts, u, keep_params=False)  # (B, K, Z)
            z, dz, dzw = self._moments(zs)
            dx = pts - mean.unsqueeze(1)
            dzw = dzw.transpose(1, 2)  # (B, Z, K)
            S = sym(dzw @ dz + R)  # (B, Z, Z)
            Ct = dzw @ dx  # (B, Z, S): C^T
            y = o - z
        L, ok, all_ok = cholesky_all(S)  # a row whose S is not PD gets NaN, never an exception for the batch
        W = solve_lower(L, Ct)  # (B, Z, S); K S K^T = C S^-1 C^T = W^T W
        Kt = solve_upper_t(L, W)  # (B, Z, S): K^T = S^-1 C^T
        new_mean = mean + (y.unsqueeze(1) @ Kt).squeeze(1)
        new_cov = sym(cov - W.transpose(-1, -2) @ W)
        new_mean = self.apply_bounds(new_mean, new_cov, noise)
        return new_mean, new_cov, (_innov(y, S, L, ok, all_ok=all_ok) if innovation else None)

    # ----- a few rows (GaussianFilter._few): the arithmetic in compiled loops, the model's calls in torch ----------
    def _weights_np(self) -> tuple[np.ndarray, np.ndarray]:
        w = self.__dict__.get("_w_np")
        if w is None:
            w = self.__dict__["_w_np"] = (np.array(self._wm_list), np.array(self._wc_list))
        return w

    def _points_few(self, kern, mn: np.ndarray, cv: np.ndarray, consts: tuple):
        """(pts (B, K, S), held: pts with the parameters inside their bounds, saved (B, K, P), status of
        :func:`._few_rows.ukf_points`)."""
        b, n = mn.shape
        k, p = 2 * n + 1, consts[3].shape[0]
        pts, held, saved = np.empty((b, k, n)), np.empty((b, k, n)), np.empty((b, k, p))
        st = kern.ukf_points(mn, cv, math.sqrt(self._c), consts[3], consts[4], consts[6], pts, held, saved)
        return pts, held, saved, st

    def _at_points(self, fn, held: np.ndarray, u: Tensor, out_dim: int) -> np.ndarray | None:
        """fn at the points held (B, K, S), each with its row's action: (B, K, out_dim) float64 (a writable
        array of the call's own result), or None when the result keeps a graph or has another shape."""
        b, k, n = held.shape
        u_k = u.expand(k, u.shape[1]) if b == 1 else u.repeat_interleave(k, 0)
        out = fn(torch.from_numpy(held.reshape(b * k, n)), u_k)
        if not isinstance(out, Tensor) or out.requires_grad or tuple(out.shape) != (b * k, out_dim):
            return None
        y = out.numpy() if out.dtype == torch.float64 and out.is_contiguous() else _c64(out).copy()
        if np.shares_memory(y, held):
            y = y.copy()
        return y.reshape(b, k, out_dim)

    def _predict_few(self, kern, mean: Tensor, cov: Tensor, u: Tensor, noise: tuple):
        """:meth:`_predict` in :mod:`._few_rows`'s loops; None hands the call back to the torch path (a
        covariance without a Cholesky factor, whose jitter and eigenvalue fallbacks live there, or a value that is
        not finite)."""
        consts = self._few_consts(noise)
        mn, cv = _c64(mean), _c64(cov)
        _, held, saved, st = self._points_few(kern, mn, cv, consts)
        if st < 0:
            return None
        y = self._at_points(self.model.dynamics, held, u, mn.shape[1])
        if y is None:
            return None
        wm, wc = self._weights_np()
        m_out, P_out = np.empty_like(mn), np.empty_like(cv)
        if not kern.ukf_moments(y, saved, st == 1, wm, wc, consts[0], m_out, P_out):
            return None  # a value that is not finite: the torch path's NaN / infinity pattern
        return torch.from_numpy(m_out), torch.from_numpy(P_out)

    def _update_few(self, kern, mean: Tensor, cov: Tensor, u: Tensor, o: Tensor, noise: tuple, sel,
                    innovation: bool):
        """:meth:`_update` in :mod:`._few_rows`'s loops (``sel``: :meth:`_linear_selection`'s); None hands
        the call back to the torch path."""
        consts = self._few_consts(noise)
        mn, cv = _c64(mean), _c64(cov)
        b, n = mn.shape
        nz = self.model.z_dim
        S, Ct = np.empty((b, nz, nz)), np.empty((b, nz, n))
        if sel is not None:
            hm = self.model.observe(mean, u)
            if hm.requires_grad or tuple(hm.shape) != (b, nz):
                return None
            y = _c64(o - hm)
            kern.gather_selected(cv, self._sel_np(sel), consts[1], S, Ct)
        else:
            pts, held, _, st = self._points_few(kern, mn, cv, consts)
            if st < 0:
                return None
            zs = self._at_points(self.model.observe, held, u, nz)
            if zs is None:
                return None
            wm, wc = self._weights_np()
            y = np.empty((b, nz))
            kern.ukf_obs_moments(zs, pts, mn, _c64(o), wm, wc, consts[1], y, S, Ct)
        m_out, P_out, nis, ll = np.empty_like(mn), np.empty_like(cv), np.empty(b), np.empty(b)
        if not kern.kalman_ukf(mn, cv, y, Ct, S, consts[2], consts[3], consts[4], consts[5],
                               m_out, P_out, nis, ll):
            return None  # an S that does not factor or a value that is not finite: as the torch path has them
        inn = None
        if innovation:
            inn = Innovation(torch.from_numpy(y), torch.from_numpy(S), torch.from_numpy(ll), torch.from_numpy(nis))
        return torch.from_numpy(m_out), torch.from_numpy(P_out), inn

    def _linear_selection(self, mean: Tensor, u: Tensor, cacheable: bool):
        """``sel`` of :meth:`_selection` when the observation picks states and none of them is a bounded
        parameter that the sigma points would clamp; else None."""
        hit = self._selection(mean, u, cacheable)
        if hit is None or hit[1] is None:
            return None
        sel = hit[1]
        if self.config.bound_mode != "none" and self._bounded:
            cols = range(mean.shape[1])[sel] if isinstance(sel, slice) else sel.tolist()
            if set(cols) & set(self._bounded):
                return None
        return sel


_innov = innovation
