"""Entry-wise small-matrix algebra for the compiled belief step (states and observations of at most
:data:`~torchbamdp.filters.smallmat.UNROLL` entries).

A vector is a list of n row tensors (R,), a matrix a list of n rows, each a list of m row tensors (R,) (a
constant matrix, e.g. the noise covariances, has 0-d entries, which broadcast). Every operation is an
expression in these entries, so the compiled graph holds only (R,)-shaped values and inductor can fuse the
whole step into one loop over the rows: in the batch-last (n, m, R) form (``_compiled_rollout._mm`` etc.) each
stack of entries and each product over k was its own loop nest over (n, m, R) with per-entry branches, ~25 loop
nests and ~30 buffers per step (docs/benchmarks.md, "Compiled planner: what each part buys"). The operations are those of the batch-last
form in the same order (a product sums k = 0, 1, ... left to right; the symmetric part is 0.5 (a_ij + a_ji)),
so both give the same numbers up to the compiler's rounding.
"""

from __future__ import annotations

from functools import reduce
from operator import add

import torch
from torch import Tensor

from ..filters import smallmat

__all__ = ["vec", "mat", "stack_vec", "stack_mat", "batch_first", "cols", "mm", "mv", "tr", "sym", "madd", "chol",
           "solve_lower", "solve_upper_t", "valid", "value_and_jac", "any_all"]

Vec = list  # [Tensor (R,)] * n
Mat = list  # [[Tensor (R,)] * m] * n


def vec(x: Tensor) -> Vec:
    """(n, R) (batch-last) or (n,) (a constant) -> its n entries."""
    return [x[i] for i in range(x.shape[0])]


def mat(x: Tensor) -> Mat:
    """(n, m, R) or (n, m) -> its entries, row by row."""
    return [[x[i, j] for j in range(x.shape[1])] for i in range(x.shape[0])]


def stack_vec(v: Vec) -> Tensor:
    """Entries -> (n, R) batch-last."""
    return torch.stack(v)


def stack_mat(a: Mat) -> Tensor:
    """Entries -> (n, m, R) batch-last."""
    return torch.stack([torch.stack(r) for r in a])


def batch_first(v: Vec) -> Tensor:
    """Entries -> (R, n), the batch-first shape the model's functions take, as the transposed view of a batch-last
    (n, R) stack: if inductor stores it (a value with several readers), it stores (n, R), whose entries the
    step's loop reads contiguously (a stored (R, n) buffer is read with stride n, and enough such reads turn
    off inductor's vectorisation of the whole loop)."""
    return torch.stack(v).T


def cols(x: Tensor) -> Vec:
    """A batch-first (R, n) model result -> its n column entries, through a batch-last copy (``.T.contiguous()``:
    stored, if at all, as (n, R); see :func:`batch_first`)."""
    xt = x.T.contiguous()
    return [xt[i] for i in range(xt.shape[0])]


def _sum(terms):
    return reduce(add, terms)


def mm(a: Mat, b: Mat) -> Mat:
    """a (n, k) @ b (k, m)."""
    k, m = len(b), len(b[0])
    return [[_sum(ai[q] * b[q][j] for q in range(k)) for j in range(m)] for ai in a]


def mv(a: Mat, v: Vec) -> Vec:
    """a (n, k) @ v (k,)."""
    return [_sum(ai[q] * v[q] for q in range(len(v))) for ai in a]


def tr(a: Mat) -> Mat:
    return [[a[i][j] for i in range(len(a))] for j in range(len(a[0]))]


def madd(a: Mat, b: Mat) -> Mat:
    return [[x + y for x, y in zip(ra, rb)] for ra, rb in zip(a, b)]


def sym(a: Mat) -> Mat:
    """The symmetric part 0.5 (a + a^T): entry (j, i) is entry (i, j) (IEEE addition commutes, so the batch-last
    form's two entries are equal too)."""
    n = len(a)
    out = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):
            out[i][j] = out[j][i] = 0.5 * (a[i][j] + a[j][i])
    return out


def chol(a: Mat) -> tuple[Mat, Tensor]:
    """(L, ok): the unrolled Cholesky of :func:`~torchbamdp.filters.smallmat.cholesky_entries` (entries above
    the diagonal are None); NaN from the first non-positive pivot of a row on, ok False there."""
    return smallmat.cholesky_entries(lambda i, j: a[i][j], len(a))


def solve_lower(L: Mat, b: Mat) -> Mat:
    """X with L X = b (forward substitution, row by row as ``_compiled_rollout._solve_lower``)."""
    rows = []
    for i in range(len(L)):
        v = list(b[i])
        for k in range(i):
            v = [x - L[i][k] * y for x, y in zip(v, rows[k])]
        rows.append([x / L[i][i] for x in v])
    return rows


def solve_upper_t(L: Mat, b: Mat) -> Mat:
    """X with L^T X = b (back substitution)."""
    n = len(L)
    rows = [None] * n
    for i in reversed(range(n)):
        v = list(b[i])
        for k in range(i + 1, n):
            v = [x - L[k][i] * y for x, y in zip(v, rows[k])]
        rows[i] = [x / L[i][i] for x in v]
    return rows


def any_all(xs, op) -> Tensor:
    """``op``-reduction (``torch.logical_and``, ``torch.maximum``, ...) of the entries ``xs``, left to right."""
    return reduce(op, xs)


def valid(mean: Vec, cov: Mat, atol: float) -> Tensor:
    """(R,) bool: :func:`~torchbamdp.belief.valid_moments`' rule (finite, symmetric to ``atol`` relative, PD
    after an ``atol`` relative jitter) on entries, as ``_compiled_rollout._valid`` on batch-last tensors."""
    n = len(cov)
    flat = [x for r in cov for x in r]
    ok = any_all([torch.isfinite(x) for x in list(mean) + flat], torch.logical_and)
    safe = [[torch.where(ok, x, torch.zeros_like(x)) for x in r] for r in cov]
    scale = any_all([x.abs() for r in safe for x in r], torch.maximum).clamp_min(1.0)
    asym = any_all([(safe[i][j] - safe[j][i]).abs() for i in range(n) for j in range(n)], torch.maximum) / scale
    jit = atol * scale
    sm = sym(safe)
    _, pd = chol([[sm[i][j] + jit if i == j else sm[i][j] for j in range(n)] for i in range(n)])
    return ok & (asym <= atol) & pd


def value_and_jac(fn, x: Vec, u: Tensor) -> tuple[Vec, Mat]:
    """fn(x, u)'s entries (O) and its Jacobian's (O, S) in x, by reverse-mode autograd: one ``torch.func.vjp`` of
    the batch-first model function at (R, S) and O pullbacks of the unit cotangents (rows are independent), the
    arithmetic of ``_compiled_rollout._value_and_jac``."""
    out, pull = torch.func.vjp(lambda st: fn(st.T, u), torch.stack(x))  # the primal batch-last (S, R)
    O = out.shape[1]
    idx = torch.arange(O, device=out.device)
    jac = []
    for j in range(O):
        g = pull((idx == j).to(out.dtype).expand_as(out))[0].contiguous()  # (S, R)
        jac.append([g[k] for k in range(g.shape[0])])
    return cols(out), jac
