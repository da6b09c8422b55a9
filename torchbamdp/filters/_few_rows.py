"""The filters' arithmetic for a few CPU rows as compiled loops (numba): what a B = 1 step costs.

A public ``step`` of one belief ran ~90 torch calls of 2-4 us each (dispatch, not arithmetic: the matrices are
3 x 3). For at most ``FEW_ROWS`` float64 CPU rows with no autograd graph, the filters hand the work between
the model's calls to these kernels, on numpy views of the same memory (``GaussianFilter._few_path``):

* :func:`values_ok`: the public methods' fused input check (:func:`~torchbamdp.filters.gaussian._psd_fast_rows`'s
  criteria: every entry finite, cov symmetric to 1e-9 of its scale, cov + 0.5e-9 scale I factors, the
  parameter estimates within the widened bounds);
* :func:`ukf_points`: Merwe's sigma points (Cholesky of P, no jitter: a row that does not factor sends the
  whole call back to the torch path, whose jitter and eigenvalue fallbacks decide it), with the parameter
  columns held inside their bounds where some point is outside;
* :func:`ukf_moments`: the predict's weighted mean and covariance of the propagated points, plus Q;
* :func:`ukf_obs_moments`: the update's observation moments (z, S, C^T) at the points;
* :func:`gather_selected`: C^T = P[sel] and S = P[sel, sel] + R for an observation that picks states;
* :func:`ekf_predict`: F P F^T + Q;
* :func:`kalman_ukf` / :func:`kalman_joseph`: the gain by a Cholesky of S and two triangular solves, the
  updated mean, the covariance (UKF: P - K S K^T; EKF: Joseph form), the parameter bounds (``bound_mode``
  project / clamp, batch-wide test as ``GaussianFilter.apply_bounds``) and the innovation's NIS and
  log-likelihood.

A kernel that meets or makes a value that is not finite (a diverged belief, an overflow) or a matrix that does
not factor says so, and the caller hands the whole call to the torch path, whose NaN and infinity patterns are
the reference. The same formulas as the torch path, in loops: results agree with it to rounding (~1e-15 relative;
tests/test_filter_fast_paths.py compares every filter's few-row path with the torch path it replaces).
Compiled on first use and cached on disk (``cache=True``); importing this module compiles nothing.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["values_ok", "ukf_points", "ukf_moments", "ukf_obs_moments", "gather_selected", "ekf_predict",
           "kalman_ukf", "kalman_joseph"]

_LOG_2PI = math.log(2.0 * math.pi)

# bound modes as integers (numba's cache keys on types, not on Python strings)
PROJECT, CLAMP, NONE = 0, 1, 2


@njit(cache=True, inline="always")
def _chol(a, L, shift):
    """L (n, n) lower with L L^T = a + shift I from a's lower triangle; False when a pivot is not > 0
    (LAPACK's potrf test: NaN fails too). L's upper triangle is zeroed."""
    n = a.shape[0]
    for i in range(n):
        for j in range(n):
            L[i, j] = 0.0
    for j in range(n):
        d = a[j, j] + shift
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        ljj = math.sqrt(d)
        L[j, j] = ljj
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / ljj
    return True


@njit(cache=True, error_model="numpy")
def values_ok(mean, cov, u, o, has_o, lo, hi, check_bounds):
    """The fused input check of (mean (B, S), cov (B, S, S), u (B, U), o (B, Z)): True when every entry is
    finite, every cov symmetric to 1e-9 of its scale (max |a_ij| over i <= j, at least 1) and cov + 0.5e-9
    scale I has a Cholesky factor, and (``check_bounds``) the parameter estimates mean[:, S - P:] lie in
    [lo, hi] (P,). False means "maybe not" (the caller's checks one by one decide)."""
    b, n = mean.shape
    p = lo.shape[0]
    L = np.empty((n, n))
    for r in range(b):
        for i in range(n):
            if not math.isfinite(mean[r, i]):
                return False
        for i in range(u.shape[1]):
            if not math.isfinite(u[r, i]):
                return False
        if has_o:
            for i in range(o.shape[1]):
                if not math.isfinite(o[r, i]):
                    return False
        scale = 1.0
        for i in range(n):
            for j in range(n):
                if not math.isfinite(cov[r, i, j]):
                    return False
                if j >= i and abs(cov[r, i, j]) > scale:
                    scale = abs(cov[r, i, j])
        for i in range(n):
            for j in range(i + 1, n):
                if not abs(cov[r, i, j] - cov[r, j, i]) <= 1e-9 * scale:
                    return False
        if not _chol(cov[r], L, 0.5e-9 * scale):
            return False
        if check_bounds:
            for i in range(p):
                v = mean[r, n - p + i]
                if not (v >= lo[i] and v <= hi[i]):
                    return False
    return True


@njit(cache=True, error_model="numpy")
def ukf_points(mean, cov, sc, lo, hi, clamp, pts, held, saved):
    """Merwe's points of N(mean (B, S), cov (B, S, S)): pts (B, K, S), K = 2S + 1, point 0 the mean, points
    1 + i and 1 + S + i the mean +- sc L[:, i] (sc = sqrt(n + lambda), L = chol(cov)). With ``clamp``, held
    (B, K, S) is pts with the last P columns held inside [lo, hi] (P,) when any point of any row is outside
    (or NaN), and saved (B, K, P) their unclamped values. Returns 0: no point clamped (held = pts); 1: some
    clamped; -1: a non-finite entry, or a covariance without a Cholesky factor (nothing usable written)."""
    b, n = mean.shape
    p = lo.shape[0]
    x = n - p
    if not (np.isfinite(mean).all() and np.isfinite(cov).all()):
        return -1
    L = np.empty((n, n))
    for r in range(b):
        if not _chol(cov[r], L, 0.0):
            return -1
        for j in range(n):
            pts[r, 0, j] = mean[r, j]
        for i in range(n):
            for j in range(n):
                d = sc * L[j, i]
                pts[r, 1 + i, j] = mean[r, j] + d
                pts[r, 1 + n + i, j] = mean[r, j] - d
    k = pts.shape[1]
    out = 0
    if clamp:
        for r in range(b):
            for q in range(k):
                for i in range(p):
                    v = pts[r, q, x + i]
                    if not (v >= lo[i] and v <= hi[i]):
                        out = 1
    for r in range(b):
        for q in range(k):
            for j in range(n):
                held[r, q, j] = pts[r, q, j]
    if out:
        for r in range(b):
            for q in range(k):
                for i in range(p):
                    v = pts[r, q, x + i]
                    saved[r, q, i] = v
                    if v < lo[i]:  # NaN stays NaN, as torch.maximum / minimum
                        v = lo[i]
                    elif v > hi[i]:
                        v = hi[i]
                    held[r, q, x + i] = v
    return out


@njit(cache=True, inline="always")
def _weighted(y, wm, wc, m, P):
    """m (n,) = sum_k wm_k y_k and P (n, n) = sum_k wc_k (y_k - m)(y_k - m)^T of y (K, n) (symmetric by
    construction: the upper triangle mirrored)."""
    k, n = y.shape
    for j in range(n):
        s = 0.0
        for q in range(k):
            s += wm[q] * y[q, j]
        m[j] = s
    for i in range(n):
        for j in range(i, n):
            s = 0.0
            for q in range(k):
                s += wc[q] * (y[q, i] - m[i]) * (y[q, j] - m[j])
            P[i, j] = s
            P[j, i] = s


@njit(cache=True, error_model="numpy")
def ukf_moments(y, saved, restore, wm, wc, Q, m_out, P_out):
    """The predict's moments of the propagated points y (B, K, S): with ``restore`` the last P columns are first
    set to ``saved`` (B, K, P) (the parameters carried unclamped); m_out (B, S), P_out (B, S, S) =
    the weighted covariance + Q, symmetrised. Returns whether every value is finite."""
    b, k, n = y.shape
    p = saved.shape[2]
    if restore:
        for r in range(b):
            for q in range(k):
                for i in range(p):
                    y[r, q, n - p + i] = saved[r, q, i]
    P = np.empty((n, n))
    for r in range(b):
        _weighted(y[r], wm, wc, m_out[r], P)
        for i in range(n):
            for j in range(n):
                P_out[r, i, j] = 0.5 * ((P[i, j] + Q[i, j]) + (P[j, i] + Q[j, i]))
    return np.isfinite(m_out).all() and np.isfinite(P_out).all()


@njit(cache=True, error_model="numpy")
def ukf_obs_moments(zs, pts, mean, o, wm, wc, R, y, S, Ct):
    """The update's moments of the observations zs (B, K, Z) at the points pts (B, K, S) of N(mean (B, S), .):
    y (B, Z) = o - z (z the weighted mean), S (B, Z, Z) = sym(sum wc dz dz^T + R), Ct (B, Z, S) =
    sum wc dz (pts - mean)^T."""
    b, k, nz = zs.shape
    n = mean.shape[1]
    z = np.empty(nz)
    P = np.empty((nz, nz))
    for r in range(b):
        _weighted(zs[r], wm, wc, z, P)
        for i in range(nz):
            y[r, i] = o[r, i] - z[i]
            for j in range(nz):
                S[r, i, j] = 0.5 * ((P[i, j] + R[i, j]) + (P[j, i] + R[j, i]))
            for j in range(n):
                s = 0.0
                for q in range(k):
                    s += wc[q] * (zs[r, q, i] - z[i]) * (pts[r, q, j] - mean[r, j])
                Ct[r, i, j] = s


@njit(cache=True, error_model="numpy")
def gather_selected(cov, sel, R, S, Ct):
    """For h = I[sel] s (+ a term free of s): Ct (B, Z, S) = P[sel, :] and S (B, Z, Z) = sym(P[sel, sel] + R)."""
    b, n, _ = cov.shape
    nz = sel.shape[0]
    for r in range(b):
        for i in range(nz):
            for j in range(n):
                Ct[r, i, j] = cov[r, sel[i], j]
            for j in range(nz):
                S[r, i, j] = 0.5 * ((cov[r, sel[i], sel[j]] + R[i, j]) + (cov[r, sel[j], sel[i]] + R[j, i]))


@njit(cache=True, error_model="numpy")
def ekf_predict(F, cov, Q, P_out):
    """P_out (B, S, S) = sym(F P F^T + Q) for F, cov (B, S, S); returns whether every entry is finite."""
    b, n, _ = cov.shape
    FP = np.empty((n, n))
    A = np.empty((n, n))
    for r in range(b):
        for i in range(n):
            for j in range(n):
                s = 0.0
                for k in range(n):
                    s += F[r, i, k] * cov[r, k, j]
                FP[i, j] = s
        for i in range(n):
            for j in range(n):
                s = 0.0
                for k in range(n):
                    s += FP[i, k] * F[r, j, k]
                A[i, j] = s + Q[i, j]
        for i in range(n):
            for j in range(n):
                P_out[r, i, j] = 0.5 * (A[i, j] + A[j, i])
    return np.isfinite(P_out).all()


@njit(cache=True, inline="always")
def _gain_row(Ct, S, y, L, W, Kt):
    """Cholesky L of S (Z, Z); W = L^-1 Ct (Z, S); Kt = L^-T W = S^-1 Ct (the gain's transpose). False (and
    nothing usable) when S does not factor."""
    nz, n = Ct.shape
    if not _chol(S, L, 0.0):
        return False
    for j in range(n):
        for i in range(nz):  # forward substitution, column j
            s = Ct[i, j]
            for k in range(i):
                s -= L[i, k] * W[k, j]
            W[i, j] = s / L[i, i]
        for i in range(nz - 1, -1, -1):  # back substitution with L^T
            s = W[i, j]
            for k in range(i + 1, nz):
                s -= L[k, i] * Kt[k, j]
            Kt[i, j] = s / L[i, i]
    return True


@njit(cache=True, inline="always")
def _innovation(y, L, ok, r, nis, ll):
    nz = y.shape[0]
    if not ok:
        nis[r] = math.nan
        ll[r] = math.nan
        return
    acc = 0.0
    logdet = 0.0
    w = np.empty(nz)
    for i in range(nz):
        s = y[i]
        for k in range(i):
            s -= L[i, k] * w[k]
        w[i] = s / L[i, i]
        acc += w[i] * w[i]
        logdet += math.log(L[i, i])
    nis[r] = acc
    ll[r] = -0.5 * (acc + 2.0 * logdet + nz * _LOG_2PI)


@njit(cache=True, inline="always")
def _bounds(mean, cov, bidx, plo, phi, mode):
    """``GaussianFilter.apply_bounds`` on mean (B, S), cov (B, S, S): nothing unless some row's parameter (the last
    P states) is outside [plo, phi] (P,) (the model's bounds now); then (project) each of the filter's bounded
    states bidx (nb,) in turn moves the row by -P[:, i] (s_i - clamp(s_i)) / P_ii (0 where P_ii <= 0), and every
    parameter is clamped to [plo, phi]."""
    b, n = mean.shape
    nb = bidx.shape[0]
    p = plo.shape[0]
    x = n - p
    if mode == NONE or nb == 0:
        return
    out = False
    for r in range(b):
        for i in range(p):
            v = mean[r, x + i]
            if v < plo[i] or v > phi[i]:
                out = True
    if not out:
        return
    for r in range(b):
        if mode == PROJECT:
            for t in range(nb):
                i = bidx[t]
                mi = mean[r, i]
                c = mi
                if c < plo[i - x]:
                    c = plo[i - x]
                elif c > phi[i - x]:
                    c = phi[i - x]
                d = mi - c
                pii = cov[r, i, i]
                coef = d / pii if pii > 0 else 0.0  # 0 where d = 0 or P_ii <= 0 (0 * inf: NaN, as in torch)
                for j in range(n):
                    mean[r, j] = mean[r, j] - cov[r, j, i] * coef
        for i in range(p):
            v = mean[r, x + i]
            if v < plo[i]:
                v = plo[i]
            elif v > phi[i]:
                v = phi[i]
            mean[r, x + i] = v


@njit(cache=True, inline="always")
def _finite(m_out, P_out, nis, ll):
    """Whether every entry of an update's outputs is finite."""
    return np.isfinite(m_out).all() and np.isfinite(P_out).all() and np.isfinite(nis).all() and np.isfinite(ll).all()


@njit(cache=True, error_model="numpy")
def kalman_ukf(mean, cov, y, Ct, S, bidx, plo, phi, mode, m_out, P_out, nis, ll):
    """The UKF's measurement update from (y (B, Z), Ct (B, Z, S), S (B, Z, Z)): m_out = mean + K y,
    P_out = sym(P - W^T W) (W = L^-1 Ct, K S K^T = W^T W), the bounds (``bound_mode`` as an integer), NIS and
    log-likelihood (B,). Returns False when a row's S does not factor or a value is not finite (the caller
    then hands the call to the torch path, whose NaN and infinity patterns are the reference)."""
    b, n = mean.shape
    nz = y.shape[1]
    L = np.empty((nz, nz))
    W = np.empty((nz, n))
    Kt = np.empty((nz, n))
    all_ok = True
    for r in range(b):
        ok = _gain_row(Ct[r], S[r], y[r], L, W, Kt)
        _innovation(y[r], L, ok, r, nis, ll)
        if not ok:
            all_ok = False
            m_out[r, :] = math.nan
            P_out[r, :, :] = math.nan
            continue
        for j in range(n):
            s = 0.0
            for i in range(nz):
                s += y[r, i] * Kt[i, j]
            m_out[r, j] = mean[r, j] + s
        for i in range(n):
            for j in range(i, n):
                s = 0.0
                for k in range(nz):
                    s += W[k, i] * W[k, j]
                v = 0.5 * ((cov[r, i, j] - s) + (cov[r, j, i] - s))
                P_out[r, i, j] = v
                P_out[r, j, i] = v
    _bounds(m_out, P_out, bidx, plo, phi, mode)
    return all_ok and _finite(m_out, P_out, nis, ll)


@njit(cache=True, error_model="numpy")
def kalman_joseph(mean, cov, y, sel, S, R, bidx, plo, phi, mode, m_out, P_out, nis, ll):
    """The EKF's measurement update for H = I[sel] (Z,): C^T = P[sel, :]; K = C S^-1; m_out = mean + K y;
    P_out = sym((I - KH) P (I - KH)^T + K R K^T) (Joseph form); bounds, NIS and log-likelihood as
    :func:`kalman_ukf`. Returns False, with nothing usable written, when a row's S does not factor (the torch
    path takes that row's gain by LU: the caller hands the batch to it) or a value is not finite."""
    b, n = mean.shape
    nz = y.shape[1]
    L = np.empty((nz, nz))
    W = np.empty((nz, n))
    Kt = np.empty((nz, n))
    Ct = np.empty((nz, n))
    A = np.empty((n, n))
    AP = np.empty((n, n))
    for r in range(b):
        for i in range(nz):
            for j in range(n):
                Ct[i, j] = cov[r, j, sel[i]]  # (P H^T)^T, as the torch path's P[:, :, sel]
        ok = _gain_row(Ct, S[r], y[r], L, W, Kt)
        _innovation(y[r], L, ok, r, nis, ll)
        if not ok:
            return False
        for j in range(n):
            s = 0.0
            for i in range(nz):
                s += y[r, i] * Kt[i, j]
            m_out[r, j] = mean[r, j] + s
        for i in range(n):  # A = I - K H: K's columns placed at sel
            for j in range(n):
                A[i, j] = 1.0 if i == j else 0.0
            for t in range(nz):
                A[i, sel[t]] -= Kt[t, i]
        for i in range(n):
            for j in range(n):
                s = 0.0
                for k in range(n):
                    s += A[i, k] * cov[r, k, j]
                AP[i, j] = s
        for i in range(n):
            for j in range(n):
                s = 0.0
                for k in range(n):
                    s += AP[i, k] * A[j, k]
                kr = 0.0
                for t in range(nz):
                    for q in range(nz):
                        kr += Kt[t, i] * R[t, q] * Kt[q, j]
                P_out[r, i, j] = s + kr
        for i in range(n):
            for j in range(i + 1, n):
                v = 0.5 * (P_out[r, i, j] + P_out[r, j, i])
                P_out[r, i, j] = v
                P_out[r, j, i] = v
    _bounds(m_out, P_out, bidx, plo, phi, mode)
    return _finite(m_out, P_out, nis, ll)
