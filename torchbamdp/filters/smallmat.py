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

__all__ = ["mm", "cholesky", "solve_lower", "solve_upper_t", "UNROLL", "MIN_BATCH"]

UNROLL = 4
MIN_BATCH = 64


def _small(a: Tensor, n: int, min_batch: int) -> bool:
    return n <= UNROLL and a.numel() >= min_batch * n * n


def mm(a: Tensor, b: Tensor) -> Tensor:
    """a (..., n, k) @ b (..., k, m). torch's batched matmul (measured: unrolling the products over k was
    7x slower at B = 16384, 3 x 3, strided elementwise operations being slow on CPU)."""
    return a @ b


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
    Lc = [[None] * n for _ in range(n)]
    ok = None
    for j in range(n):
        d = a[..., j, j]
        for k in range(j):
            d = d - Lc[j][k] * Lc[j][k]
        good = d > 0
        ok = good if ok is None else ok & good
        ljj = torch.sqrt(torch.where(good, d, torch.full_like(d, math.nan)))
        Lc[j][j] = ljj
        for i in range(j + 1, n):
            v = a[..., i, j]
            for k in range(j):
                v = v - Lc[i][k] * Lc[j][k]
            Lc[i][j] = v / ljj
    zero = torch.zeros_like(a[..., 0, 0])
    L = torch.stack([torch.stack([Lc[i][j] if j <= i else zero for j in range(n)], -1) for i in range(n)], -2)
    return L, ok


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
