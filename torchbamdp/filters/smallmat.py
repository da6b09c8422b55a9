"""Batched linear algebra for the small matrices of filtering (S, Z of a few entries), fast at large B.

torch's batched ``bmm``/LAPACK calls on CPU cost about a microsecond per 3 x 3 matrix; at B = 16384 rows
that dominated a filter step. For sizes up to ``UNROLL`` these helpers unroll the Cholesky factorisation and the
triangular solves into a few elementwise operations over the batch (same results to rounding,
differentiable; at B = 16384 measured 2.6x faster than ``cholesky_ex`` for 2 x 2 and 26x faster than
``solve_triangular``); larger matrices, and small batches (where one library call is cheaper than a few
dozen elementwise ones), go to torch.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["mm", "sym", "eig_root", "cholesky", "cholesky_entries", "cholesky_all", "is_pd", "solve_lower", "solve_upper_t", "cho_solve", "UNROLL",
           "MIN_BATCH"]

UNROLL = 4
MIN_BATCH = 64


def _small(a: Tensor, n: int, min_batch: int) -> bool:
    return n <= UNROLL and a.numel() >= min_batch * n * n


def mm(a: Tensor, b: Tensor) -> Tensor:
    """a (..., n, k) @ b (..., k, m). torch's batched matmul (measured: unrolling the products over k was
    7x slower at B = 16384, 3 x 3, strided elementwise operations being slow on CPU)."""
    return a @ b


_SYM: dict = {}
_EYE: dict = {}


def _eye(n: int, like: Tensor) -> Tensor:
    key = (n, like.dtype, like.device)
    e = _EYE.get(key)
    if e is None:
        e = _EYE[key] = torch.eye(n, dtype=like.dtype, device=like.device)
    return e


def sym(a: Tensor) -> Tensor:
    """(B, n, n) -> its symmetric part (a + a^T) / 2 as one matrix product of the rows a.view(B, n^2) with the
    constant (n^2, n^2) matrix (I + T) / 2 (T the transposition): measured 5-8x faster than the elementwise
    form at B = 16384 (elementwise operations on transposed 2 x 2 and 3 x 3 views are slow on CPU) and the
    same bits for finite entries (each output adds two exact halves and exact zeros); a row with a
    non-finite entry comes back all NaN or infinite (0 * inf), as invalid as before."""
    b, n = a.shape[0], a.shape[-1]
    key = (n, a.dtype, a.device)
    M = _SYM.get(key)
    if M is None:
        perm = torch.arange(n * n, device=a.device).view(n, n).T.reshape(-1)
        eye = torch.eye(n * n, dtype=a.dtype, device=a.device)
        M = _SYM[key] = 0.5 * (eye + eye[perm])
    return (a.reshape(b, n * n) @ M).view(b, n, n)


def cholesky(a: Tensor, *, min_batch: int = MIN_BATCH) -> tuple[Tensor, Tensor]:
    """(L (..., n, n) lower with L L^T = a, ok (...,) bool): rows that are not positive definite get NaN
    (never an exception), like ``torch.linalg.cholesky_ex`` with its info (a pivot that is not > 0).
    ``min_batch``: the smallest batch that is unrolled (0: always, up to ``UNROLL``, as a compiled graph
    wants: no data-dependent branch, elementwise operations the compiler fuses)."""
    n = a.shape[-1]
    if not _small(a, n, min_batch):
        L, info = torch.linalg.cholesky_ex(a)
        ok = info == 0
        return torch.where(ok[..., None, None], L, torch.full_like(L, math.nan)), ok
    Lc, ok = cholesky_entries(lambda i, j: a[..., i, j], n)
    zero = torch.zeros_like(a[..., 0, 0])
    L = torch.stack([Lc[i][j] if j <= i else zero for i in range(n) for j in range(n)], -1)
    return L.view(*a.shape), ok


def cholesky_all(a: Tensor) -> tuple[Tensor, Tensor, bool]:
    """(L, ok, bool(ok.all())): :func:`cholesky` at the default ``min_batch``, which also says whether every
    row factored (one test; at small B the NaN fill is skipped when all did)."""
    n = a.shape[-1]
    if _small(a, n, MIN_BATCH):
        L, ok = cholesky(a)
        return L, ok, bool(ok.all())
    L, info = torch.linalg.cholesky_ex(a)
    ok = info == 0
    if bool(ok.all()):
        return L, ok, True
    return torch.where(ok[..., None, None], L, torch.full_like(L, math.nan)), ok, False


def cho_solve(L: Tensor, b: Tensor) -> Tensor:
    """X with L L^T X = b (L from :func:`cholesky`): :func:`solve_lower` then :func:`solve_upper_t`, or one
    ``torch.cholesky_solve`` where those go to torch."""
    n = L.shape[-1]
    if _small(L, n, MIN_BATCH):
        return solve_upper_t(L, solve_lower(L, b))
    return torch.cholesky_solve(b, L)


def is_pd(a: Tensor, *, shift: Tensor | None = None, shift_scale: float = 1.0, min_batch: int = MIN_BATCH
          ) -> Tensor:
    """(...,) bool: the ``ok`` of :func:`cholesky` of a + shift_scale * shift I (every pivot > 0; False for a
    non-finite entry), without assembling the factor; ``shift`` (B,) or None."""
    n = a.shape[-1]
    if not _small(a, n, min_batch):
        if shift is not None:
            a = torch.addcmul(a, shift.view(-1, 1, 1), _eye(n, a), value=shift_scale)
        return torch.linalg.cholesky_ex(a)[1] == 0
    if shift is not None:
        shift = shift_scale * shift
    Lc = [[None] * n for _ in range(n)]
    ok = None
    for j in range(n):
        d = a[..., j, j] if shift is None else a[..., j, j] + shift
        for k in range(j):
            d = d - Lc[j][k] * Lc[j][k]
        good = d > 0
        ok = good if ok is None else ok & good
        if j == n - 1:
            break
        ljj = torch.sqrt(torch.where(good, d, torch.full_like(d, math.nan)))
        for i in range(j + 1, n):
            v = a[..., i, j]
            for k in range(j):
                v = v - Lc[i][k] * Lc[j][k]
            Lc[i][j] = v / ljj
    return ok


def solve_lower(L: Tensor, b: Tensor, *, min_batch: int = MIN_BATCH) -> Tensor:
    """X with L X = b; L (..., n, n) lower, b (..., n, m); ``min_batch`` as in :func:`cholesky`."""
    n = L.shape[-1]
    if not _small(L, n, min_batch):
        return torch.linalg.solve_triangular(L, b, upper=False)
    rows = []
    for i in range(n):
        v = b[..., i, :]
        for k in range(i):
            v = v - L[..., i, k:k + 1] * rows[k]
        rows.append(v / L[..., i, i:i + 1])
    return torch.stack(rows, -2)


def solve_upper_t(L: Tensor, b: Tensor, *, min_batch: int = MIN_BATCH) -> Tensor:
    """X with L^T X = b; L (..., n, n) lower, b (..., n, m); ``min_batch`` as in :func:`cholesky`."""
    n = L.shape[-1]
    if not _small(L, n, min_batch):
        return torch.linalg.solve_triangular(L.transpose(-1, -2), b, upper=True)
    rows = [None] * n
    for i in reversed(range(n)):
        v = b[..., i, :]
        for k in range(i + 1, n):
            v = v - L[..., k, i:i + 1] * rows[k]
        rows[i] = v / L[..., i, i:i + 1]
    return torch.stack(rows, -2)


def cholesky_entries(entry, n: int):
    """The unrolled Cholesky on matrix entries: ``entry(i, j)`` gives a_ij (any batch layout, i >= j read);
    returns (Lc, ok): Lc[i][j] for j <= i (None above), NaN from the first non-positive pivot on, and ok where
    every pivot is positive. Shared by :func:`cholesky` (batch-first) and the compiled roll-out (batch-last)."""
    Lc = [[None] * n for _ in range(n)]
    ok = None
    for j in range(n):
        d = entry(j, j)
        for k in range(j):
            d = d - Lc[j][k] * Lc[j][k]
        good = d > 0
        ok = good if ok is None else ok & good
        ljj = torch.sqrt(torch.where(good, d, torch.full_like(d, math.nan)))
        Lc[j][j] = ljj
        for i in range(j + 1, n):
            v = entry(i, j)
            for k in range(j):
                v = v - Lc[i][k] * Lc[j][k]
            Lc[i][j] = v / ljj
    return Lc, ok


def eig_root(a: Tensor) -> Tensor:
    """V diag(sqrt(max(w, 0))) for symmetric (R, S, S) rows (a factor of the PSD part: root root^T = the matrix
    with its negative eigenvalues clipped to 0); NaN for a row that is not finite or whose eigh does not converge
    (a wildly ill-conditioned, diverged belief; measured on the planar model at prior mass std 31.6, Fig. mass2D),
    row by row: never an exception for the batch, and the other rows keep their roots. The last resort of the
    belief MDP's sampling factor (``belief_mdp._chol_psd``) and of the UKF's sigma-point factor."""
    fin = torch.isfinite(a).flatten(1).all(1)
    eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
    safe = torch.where(fin[:, None, None], a, eye)
    try:
        w, v = torch.linalg.eigh(safe)
        root = v * w.clamp_min(0).sqrt().unsqueeze(-2)
    except RuntimeError:  # some row did not converge: one at a time, NaN for those that fail
        parts = []
        for r in range(safe.shape[0]):
            try:
                w, v = torch.linalg.eigh(safe[r])
                parts.append(v * w.clamp_min(0).sqrt().unsqueeze(-2))
            except RuntimeError:
                parts.append(torch.full_like(safe[r], float("nan")))
        root = torch.stack(parts)
    return torch.where(fin[:, None, None], root, torch.full_like(root, float("nan")))
