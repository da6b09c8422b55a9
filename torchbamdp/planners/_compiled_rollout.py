"""Compiled belief-MDP steps for :class:`~torchbamdp.planners.MCTSDPW` (``TORCHBAMDP_COMPILE=1``).

Two side-effect-free step functions of tensors, each wrapped once in ``torch.compile`` with the row dimension
marked dynamic (one graph for every wave size, B and W), never unrolled. With the position controller as the
roll-out policy (the paper's, and every preset's) a whole roll-out is **one compiled call**: the step inside a
``while_loop`` (a loop in the compiled code around the one step graph, the step index and gamma^t read from
tables by t); another roll-out policy acts outside the graph, so its roll-out calls the step graph once per
step. The expansion G is the belief step with the action given; with the position controller it runs in the
same compiled call as the roll-outs from the new children (:meth:`CompiledRollout.expand_rollout`: one call
per wave). Inductor's settings are :data:`INDUCTOR_OPTIONS`.

* the **belief step** (the roll-out step and, with the action given, the expansion's G): the roll-out
  policy's action (a :class:`PositionController`'s gains passed in, or an action computed outside), the
  reward, the standard-normal draws of the transition computed **inside the graph** from the rows'
  :class:`~torchbamdp.random.RowRNG` keys and the tag keys passed as int64 data (no tag value recompiles;
  the integer hash compiled bit for bit, the Box-Muller transform :func:`box_muller` fused into the step's
  kernel, equal to ``RowRNG.normal`` to an ulp), the transition sample, the EKF predict and update with Jacobians by
  reverse-mode autograd traced in the graph (``torch.func.vjp`` of the model's batch-first
  ``dynamics``/``observe``, one pullback per output: rows are independent), the bounds, the validity of the new
  belief (:func:`~torchbamdp.belief.valid_moments`' rule), and the roll-out's bookkeeping (discounted return,
  alive rows, the pessimistic value of a roll-out that diverges);
* the **state step** (``rollout_mode="state"``): policy, reward, dynamics with process noise drawn in the
  graph, bookkeeping.

Inside, matrices are batch-last ((S, R), (S, S, R)) so that inductor vectorises every loop over the rows; for
states and observations of at most :data:`~torchbamdp.filters.smallmat.UNROLL` entries (the 1D model) the belief
step is written on entries instead (:mod:`._entries`, :meth:`CompiledRollout._make_entry_graphs`): every value a
(R,) row tensor, so the step lowers to one vectorised loop over the rows (1.85x the batch-last form per B = 30
tree-step at bbac81b, docs/benchmarks.md "Compiled planner: what each part buys").
No Python cache is read inside (Q, R, the noise factors and the bounds come in as tensors) and nothing
branches on data: the two rare fallbacks of the eager code (the eigenvalue factor of a covariance that is
not PD to working precision, the LU gain of an innovation covariance that is not PD) are OR-ed into one
flag per row over the whole roll-out (one host read per roll-out, not per step), and the rows that needed one
are redone eagerly (rows are independent), so results stay those of the eager reference.

The eager ``MCTSDPW._rollout_eager`` / ``_generate_eager`` stay the reference and the fallback:
``TORCHBAMDP_COMPILE=0`` (the library's default), no working compiler, another filter than
:class:`~torchbamdp.filters.EKF`, or a model whose tensors require grad all use them; a compile that fails
warns once and the planner stays eager. Tolerances against eager (tests/test_compiled_rollout.py,
tests/test_planner.py): 1D root Q and returns to 1e-10 absolute, planar to 1e-7 relative (inductor's rounding
meets an ill-conditioned update; the flagged rows are redone as a smaller eager batch, which rounds slightly
differently there).

Inductor's compiled code persists in its on-disk cache (``TORCHINDUCTOR_CACHE_DIR``, default
``/tmp/torchinductor_$USER``), so only the first process on a machine pays the cold compile; every process
still pays dynamo's tracing (13-30 s for the 1D graphs, docs/benchmarks.md "Compile times").
"""

from __future__ import annotations

import math
import os

import torch
from torch import Tensor

from ..belief import VALID_ATOL
from ..filters.ekf import EKF
from ..filters import smallmat
from ..filters.smallmat import UNROLL
from ..random import _GOLD, _mix, _srl, _tag_key
from . import _entries as E
from ._inductor_fixes import subgraph_buffers_fix
from ._select_pushdown import pass_options
from .rollout import PositionController

__all__ = ["CompiledRollout", "compile_requested", "row_normal", "row_normals", "row_normal_entries", "gold_table",
           "BELIEF_ROLLOUT_MAX_STATE", "CPP_WRAPPER_MAX_STATE", "ENTRYWISE_OPTIONS"]


#: The largest augmented state whose belief roll-out is compiled by default (``CompiledRollout.belief_rollout``):
#: the compiled 1D (S = 3) belief roll-out is 2.7x eager, the planar (S = 9) one 0.82-0.9x (its 9 x 9
#: factorisations stay library calls inside the graph; docs/benchmarks.md).
BELIEF_ROLLOUT_MAX_STATE = 4


#: Inductor settings of the compiled steps (``torch.compile(options=...)``). The per-call cost of a small step
#: is inductor's Python wrapper, not its kernels, so: no size/stride/alignment asserts on the inputs (dynamo's
#: guards already check them; inside the roll-out loop they re-checked every step), stacks and cats as
#: pointwise loads (no staging buffer and alias view per stacked entry: ~40 fewer allocations per 1D step),
#: and the roll-out's ``while_loop`` marked cacheable in inductor's on-disk FX graph cache (torch 2.13 bypasses
#: the cache for every higher-order op; the key hashes the loop's body graphs too: a changed body misses the
#: cache, checked with a body constant changed between processes), so a warm process loads it instead of
#: compiling it again (~30-60 s here). Measured: docs/benchmarks.md, "Compiled planner: what each part buys".
INDUCTOR_OPTIONS: dict = {
    "size_asserts": False,
    "alignment_asserts": False,
    "force_pointwise_cat": True,
    "unsafe_marked_cacheable_functions": {"torch.ops.higher_order.while_loop": torch.__version__},
}


#: Inductor settings added for the entry-wise belief graphs (S, Z <= ``UNROLL``, :mod:`._entries`), so that the
#: step's loop over the rows is vectorised: the few stacks of entries are real concatenations into batch-last
#: buffers (a pointwise stack is inlined into each of its readers as masked loads whose index arithmetic turns
#: off inductor's vectorisation of the loop), and values with several readers are stored only above 100
#: operations (inductor's CPU default is 50: the reverse-mode Jacobians' batch-first (R, S) gradients then get
#: stored with stride S, read non-contiguously, which also turns the vectorisation off). Measured on the 1D
#: step: docs/benchmarks.md, "Compiled planner: what each part buys". Also the graph pass
#: :class:`._select_pushdown.SelectPushdown`
#: (the step's entries read from where they are computed, not from the stacks the model's batch-first functions
#: need: 3 loop nests per 1D step instead of 22; the same table).
ENTRYWISE_OPTIONS: dict = {"force_pointwise_cat": False, "realize_cpu_opcount_threshold": 100, **pass_options()}


#: The largest augmented state (and observation) whose compiled steps use inductor's C++ wrapper
#: (``cpp_wrapper``): there every small-matrix operation is unrolled (:data:`~torchbamdp.filters.smallmat.UNROLL`),
#: so the step has no library call, and the roll-out's ``while_loop`` then runs in C++ rather than in a Python
#: wrapper that allocates each step's ~30 buffers and calls its kernels one by one (measured side by side, 1D:
#: B = 1 1.25-1.7x, B = 30 1.03-1.12x; docs/benchmarks.md, "Compiled planner: what each part buys"). Larger states (planar, S = 9: LAPACK factorisations inside the
#: graph) keep the Python wrapper. ``TORCHBAMDP_INDUCTOR_OPTIONS='{"cpp_wrapper": false}'`` turns it off.
CPP_WRAPPER_MAX_STATE = UNROLL


def compile_requested() -> bool:
    """True when the environment asks for the compiled steps: ``TORCHBAMDP_COMPILE=1``."""
    return os.environ.get("TORCHBAMDP_COMPILE", "0").strip() not in ("", "0", "false", "False", "no")


def gold_table(n: int, device=None) -> Tensor:
    """(n,) int64 j * golden-ratio constant (wrapping), the element offsets of :meth:`RowRNG._bits`. Passed into
    the compiled graphs as data: written inside, inductor folds the product into a 64-bit index expression
    that overflows its printer."""
    return torch.arange(n, dtype=torch.int64, device=device) * _GOLD


def row_normal(keys: Tensor, tag_key: Tensor, n: int, dtype: torch.dtype, gold: Tensor) -> Tensor:
    """``RowRNG(keys).normal(tag, n)`` **transposed**, (n, R), with the tag's key ``_tag_key(tag)`` given as an
    int64 0-d tensor (traceable: inside a compiled graph the tag is data, not a constant) and ``gold`` =
    :func:`gold_table` of at least 2 n entries. The same integer hash and Box-Muller expression as
    :meth:`RowRNG.normal`: bit for bit uncompiled, to an ulp compiled (:func:`box_muller`)."""
    base = _mix(keys + tag_key)  # (R,)
    bits = _mix(base.unsqueeze(0) + gold[:2 * n].unsqueeze(1))  # (2n, R)
    u1 = (_srl(bits[:n], 11).to(dtype) + 1.0) * (2.0 ** -53)  # (0, 1]
    u2 = _srl(bits[n:], 11).to(dtype) * (2.0 ** -53)
    return box_muller(u1, u2)


def row_normals(keys: Tensor, tag_keys: Tensor, ns: tuple[int, ...], dtype: torch.dtype, gold: Tensor
                ) -> list[Tensor]:
    """[:func:`row_normal` (keys, tag_keys[i], ns[i]) for each i], the Box-Muller transforms of all of them in
    one :func:`box_muller` expression (elementwise, so the same numbers)."""
    u1s, u2s = [], []
    for i, n in enumerate(ns):
        bits = _mix(_mix(keys + tag_keys[i]).unsqueeze(0) + gold[:2 * n].unsqueeze(1))  # (2n, R)
        u1s.append((_srl(bits[:n], 11).to(dtype) + 1.0) * (2.0 ** -53))
        u2s.append(_srl(bits[n:], 11).to(dtype) * (2.0 ** -53))
    return list(box_muller(torch.cat(u1s), torch.cat(u2s)).split(list(ns)))


def row_normal_entries(keys: Tensor, tag_keys: Tensor, ns: tuple[int, ...], dtype: torch.dtype, gold: Tensor
                       ) -> list[list[Tensor]]:
    """:func:`row_normals` as entries: for each i, the ns[i] draws as (R,) tensors (the same integer hash and
    Box-Muller expression, entry by entry: the same numbers)."""
    out = []
    for i, n in enumerate(ns):
        base = _mix(keys + tag_keys[i])  # (R,)
        bits = [_mix(base + gold[j]) for j in range(2 * n)]
        out.append([box_muller((_srl(bits[j], 11).to(dtype) + 1.0) * (2.0 ** -53),
                               _srl(bits[n + j], 11).to(dtype) * (2.0 ** -53)) for j in range(n)])
    return out


def box_muller(u1: Tensor, u2: Tensor) -> Tensor:
    """sqrt(-2 log u1) cos(2 pi u2), the expression of :meth:`RowRNG.normal` (so the uncompiled steps draw its
    numbers bit for bit). Compiled, inductor fuses it with the integer hash into the step's kernel, and its
    vectorised log/cos (SLEEF) differ from ATen's (MKL's vector math) by an ulp in ~3% of the draws (measured:
    at most 4.5e-16 relative); an opaque ATen op kept the draws bit-identical but cost ~20-30 us per step (its
    own dispatch, six unfused passes, and the kernel boundary around it: docs/benchmarks.md, "Compiled planner: what each part buys")."""
    return torch.sqrt(-2.0 * torch.log(u1)) * torch.cos((2.0 * math.pi) * u2)


# ---- batch-last ("structure of arrays") small-matrix algebra: a matrix batch is (n, m, R), a vector batch
# (n, R), so that every elementwise operation of the compiled graph runs along the R rows (inductor vectorises
# the innermost dimension; batch-first (R, 3, 3) tensors left it 3 of 16 lanes wide, ~5x slower).

def _mm(a: Tensor, b: Tensor) -> Tensor:
    """a (n, k, R) @ b (k, m, R) -> (n, m, R): a broadcast product and a sum over k (fused by inductor)."""
    return (a.unsqueeze(2) * b.unsqueeze(0)).sum(1)


def _mv(a: Tensor, b: Tensor) -> Tensor:
    """a (n, k) @ b (k, R) -> (n, R) as a broadcast product and a sum over k (fused into the step's kernel; a
    library matrix product there was a separate call, ~40 us at R = 600, for 3 x 3 noise factors)."""
    return (a.unsqueeze(-1) * b.unsqueeze(0)).sum(1)


def _tr(a: Tensor) -> Tensor:
    return a.transpose(0, 1)


def _sym(a: Tensor) -> Tensor:
    """The symmetric part, as :func:`~torchbamdp.filters.gaussian.sym`."""
    return 0.5 * (a + a.transpose(0, 1))


def _chol(a: Tensor) -> tuple[Tensor, Tensor]:
    """(L (n, n, R) lower with L L^T = a, ok (R,)), the unrolled recursion of
    :func:`~torchbamdp.filters.smallmat.cholesky` (same operations) for n <= ``UNROLL``, LAPACK beyond; a row
    that is not positive definite gets ok False and NaN in L."""
    n = a.shape[0]
    if n > UNROLL:
        L, ok = smallmat.cholesky(a.permute(2, 0, 1), min_batch=0)
        return L.permute(1, 2, 0), ok
    Lc, ok = smallmat.cholesky_entries(lambda i, j: a[i, j], n)
    zero = torch.zeros_like(a[0, 0])
    return torch.stack([torch.stack([Lc[i][j] if j <= i else zero for j in range(n)]) for i in range(n)]), ok


def _solve_lower(L: Tensor, b: Tensor) -> Tensor:
    """X (n, m, R) with L X = b (:func:`~torchbamdp.filters.smallmat.solve_lower`'s recursion)."""
    n = L.shape[0]
    if n > UNROLL:
        return smallmat.solve_lower(L.permute(2, 0, 1), b.permute(2, 0, 1), min_batch=0).permute(1, 2, 0)
    rows = []
    for i in range(n):
        v = b[i]
        for k in range(i):
            v = v - L[i, k].unsqueeze(0) * rows[k]
        rows.append(v / L[i, i].unsqueeze(0))
    return torch.stack(rows)


def _solve_upper_t(L: Tensor, b: Tensor) -> Tensor:
    """X (n, m, R) with L^T X = b (:func:`~torchbamdp.filters.smallmat.solve_upper_t`'s recursion)."""
    n = L.shape[0]
    if n > UNROLL:
        return smallmat.solve_upper_t(L.permute(2, 0, 1), b.permute(2, 0, 1), min_batch=0).permute(1, 2, 0)
    rows = [None] * n
    for i in reversed(range(n)):
        v = b[i]
        for k in range(i + 1, n):
            v = v - L[k, i].unsqueeze(0) * rows[k]
        rows[i] = v / L[i, i].unsqueeze(0)
    return torch.stack(rows)


def _eye(n: int, like: Tensor) -> Tensor:
    return torch.eye(n, dtype=like.dtype, device=like.device).unsqueeze(-1)  # (n, n, 1)


def _valid(mean: Tensor, cov: Tensor, atol: float = VALID_ATOL) -> Tensor:
    """:func:`~torchbamdp.belief.valid_moments` on mean (S, R), cov (S, S, R) (same criterion)."""
    ok = torch.isfinite(mean).all(0) & torch.isfinite(cov).flatten(0, 1).all(0)
    safe = torch.where(ok, cov, torch.zeros_like(cov))
    scale = safe.abs().amax(dim=(0, 1)).clamp_min(1.0)
    asym = (safe - _tr(safe)).abs().amax(dim=(0, 1)) / scale
    _, pd = _chol(0.5 * (safe + _tr(safe)) + (atol * scale) * _eye(cov.shape[0], cov))
    return ok & (asym <= atol) & pd


def _value_and_jac(fn, s: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """fn(s, u) (O, R) and its Jacobian (O, S, R) in s (S, R) by reverse-mode autograd: one ``torch.func.vjp``
    of the batch-first model function and O pullbacks of the unit cotangents e_j (rows are independent, so
    pulling e_j back through the batch gives every row's j-th Jacobian row; the arithmetic of
    :func:`~torchbamdp.filters.jacobian.value_and_jacobian`). ``vjp`` rather than ``jacrev``: ``jacrev``'s
    vmap specialises the row count in the graph."""
    out, pull = torch.func.vjp(lambda x: fn(x, u), s.T)  # the model sees batch-first (R, S) views
    O = out.shape[1]
    cols = torch.arange(O, device=s.device)
    rows = [pull((cols == j).to(out.dtype).expand_as(out))[0].T for j in range(O)]  # (S, R) each
    return out.T, torch.stack(rows)


def _projection_coef(d: Tensor, pii: Tensor) -> Tensor:
    """d / p_ii where the bounded entry moved (d != 0) and its variance is positive, else 0: the estimate
    projection's step along the covariance column (``GaussianFilter``'s ``project`` bound mode)."""
    return torch.where((d != 0) & (pii > 0), d / torch.where(pii > 0, pii, torch.ones_like(pii)), torch.zeros_like(d))


def _bookkeeping(r: Tensor, ok: Tensor, stepped_ok: Tensor, steps: Tensor, t: Tensor, disc: Tensor, gamma: float,
                 ret: Tensor, alive: Tensor, fb: Tensor, pess) -> tuple[Tensor, Tensor, Tensor]:
    """The roll-out's bookkeeping of one step (``MCTSDPW._rollout``): (ret, alive, fb) after adding gamma^t r for
    the live rows, the pessimistic value ``pess()`` (R,) of the remaining steps where the new belief is not valid,
    the fallback flag where a factorisation needed one (``stepped_ok`` False), and the alive rows (all (R,))."""
    live = (steps > t) & alive
    zero = torch.zeros_like(r)
    ret = ret + torch.where(live, disc * r, zero)
    broke = live & ~ok & (steps > t + 1)
    ret = ret + torch.where(broke, disc * gamma * pess(), zero)
    return ret, alive & ok, fb | (live & ~stepped_ok)


class CompiledRollout:
    """The compiled belief and state steps for one planner's model, filter and roll-out policy.

    Args:
        planner: the :class:`~torchbamdp.planners.MCTSDPW` whose ``_rollout`` / ``_expand`` call it.
        compile: False runs the same step functions uncompiled (the tests' equality checks).
        belief_graph: False keeps the expansion G and the belief roll-out eager (only the state step compiled);
            default True (measured at planar S = 9: the compiled expansion is what brings the state-roll-out
            planner to its target, while its compiled belief roll-out is 0.82x eager, docs/benchmarks.md).
        cpp_wrapper: inductor's C++ wrapper for the graphs; default: for S, Z <= :data:`CPP_WRAPPER_MAX_STATE`
            (``MCTSDPW`` retries without it once when compiling or running with it fails).
        belief_rollout: whether the belief roll-out runs through the compiled graph (the expansion G does
            whenever ``belief_graph``); default: for augmented states of at most
            :data:`BELIEF_ROLLOUT_MAX_STATE` entries, where it pays (1D, S = 3: 2.7x eager); planar (S = 9)
            stays eager (compiled 0.82-0.9x eager in two measurements, docs/benchmarks.md).
    """

    def __init__(self, planner, *, compile: bool = True, belief_graph: bool | None = None,
                 belief_rollout: bool | None = None, cpp_wrapper: bool | None = None) -> None:
        self.planner = planner
        self.compiled = compile
        m, f = planner.model, planner.mdp.filter
        self.belief_graph = True if belief_graph is None else belief_graph
        self.belief_rollout = self.belief_graph and (m.s_dim <= BELIEF_ROLLOUT_MAX_STATE if belief_rollout is None
                                                     else bool(belief_rollout))
        pol = planner.rollout_policy
        self._pc = type(pol) is PositionController
        self.pos = tuple(pol._pos) if self._pc else tuple(m.position_index)
        self.vel = tuple(pol._vel) if self._pc else tuple(m.velocity_index)
        self.bounded = tuple(f._bounded)
        self.bound_mode = f.config.bound_mode
        self.gamma = float(planner.config.discount)
        self._t = {}
        self._gold = gold_table(2 * max(m.s_dim, m.z_dim), m.device)
        # Static shapes except the row dimension (and the step table's length), marked dynamic at the first call
        # (``dynamic=True`` would also make the state size and the closure's indices symbolic: slower code)
        # S, Z <= UNROLL: the belief step on entries (one fused loop over the rows); larger: batch-last tensors
        self.entrywise = max(m.s_dim, m.z_dim) <= UNROLL
        opts = dict(INDUCTOR_OPTIONS)
        if cpp_wrapper if cpp_wrapper is not None else max(m.s_dim, m.z_dim) <= CPP_WRAPPER_MAX_STATE:
            opts["cpp_wrapper"] = True
        env_opts = {}
        if os.environ.get("TORCHBAMDP_INDUCTOR_OPTIONS"):  # benchmarks: other inductor settings, as JSON
            import json
            env_opts = json.loads(os.environ["TORCHBAMDP_INDUCTOR_OPTIONS"])
            opts.update(env_opts)
        if cpp_wrapper is False:  # asked for explicitly (the planner's retry after a C++-wrapper failure)
            opts.pop("cpp_wrapper", None)
        # the entry-wise belief graphs add theirs (the environment's settings still win)
        bopts = {**opts, **{k: v for k, v in ENTRYWISE_OPTIONS.items() if k not in env_opts}} if self.entrywise else opts
        if compile:  # an older torch without one of these settings: leave it out (torch.compile rejects it)
            import torch._inductor.config as icfg
            opts = {k: v for k, v in opts.items() if hasattr(icfg, k)}
            bopts = {k: v for k, v in bopts.items() if hasattr(icfg, k)}
        self.options = dict(opts)  # the inductor settings of this planner's state graphs (and planar's belief ones)
        self.belief_options = dict(bopts)  # those of its belief graphs (G, roll-out, the fused call)

        def wrap(fn, o=opts):
            return torch.compile(fn, dynamic=None, options=o or None) if compile else fn
        state_step = self._make_state_step()
        if self.entrywise:
            belief_step, belief_loop, expand_loop = self._make_entry_graphs()
        else:
            belief_step = self._make_belief_step()
            # The whole roll-out of the position controller as one call: the same step in a ``while_loop`` (one
            # graph for the step, looped inside the compiled code, not unrolled: the compile costs one step's)
            belief_loop = self._make_loop(belief_step, state=False)
            expand_loop = self._make_expand_loop(belief_step, belief_loop) if belief_loop is not None else None
        self._belief_fn = wrap(belief_step, bopts)
        self._state_fn = wrap(state_step)
        self._looped = belief_loop is not None
        if self._looped:
            self._belief_loop_fn = wrap(belief_loop, bopts)
            self._expand_loop_fn = wrap(expand_loop, bopts)
            self._state_loop_fn = wrap(self._make_loop(state_step, state=True))
        self._marked = set()

    @staticmethod
    def usable(planner) -> bool:
        """True when the compiled steps compute what the eager ones do: an exact :class:`EKF` and a model
        whose tensors do not require grad, with a belief MDP that learns (``learn_in_search``) and rewards the
        belief mean (``reward_at="mean"``)."""
        f, mdp = planner.mdp.filter, planner.mdp
        return type(f) is EKF and planner.model.cache_key() is not None and mdp.learn_params and \
            mdp.reward_at == "mean"

    # ---------------------------------------------------------------------------------------- graphs
    def _pessimistic(self):
        """fn(mean (S, R), k (R,) int) -> r_worst(mean) * (1 + gamma + ... + gamma^(k-1)), as
        ``MCTSDPW._pessimistic`` computes it."""
        m, g = self.planner.model, self.gamma
        U = m.u_dim

        def pess(mean: Tensor, k: Tensor) -> Tensor:
            # the 2^U corners of the action box; computed, not a tensor literal (a constant tensor inside the
            # roll-out's while_loop body reaches inductor's kernel as None in torch 2.13)
            c = torch.arange(2 ** U, device=mean.device).unsqueeze(1) >> torch.arange(U, device=mean.device)
            corners = (2.0 * (c & 1).to(mean.dtype) - 1.0) * m.u_max
            R = mean.shape[1]
            r = m.reward(mean.T.repeat_interleave(2 ** U, 0), corners.repeat(R, 1)).view(R, 2 ** U).amin(1)
            kf = k.to(mean.dtype)
            geo = kf if g == 1.0 else (1.0 - g ** kf) / (1.0 - g)
            return r * geo
        return pess

    def _policy_graph(self):
        """fn(mean (S, R), u_in (R, U), use_pol, kp, kd) -> u (R, U): the position controller's action from
        the gains passed in where ``use_pol``, else ``u_in`` (an action computed outside)."""
        m = self.planner.model
        pos, vel = list(self.pos), list(self.vel)

        def act(mean: Tensor, u_in: Tensor, use_pol: Tensor, kp: Tensor, kd: Tensor) -> Tensor:
            u = -kp * mean[pos].T - kd * mean[vel].T
            u = torch.maximum(torch.minimum(u, m.u_max), -m.u_max)
            return torch.where(use_pol, u, u_in)
        return act

    def _make_belief_step(self):
        m = self.planner.model
        bounded, bound_mode, gamma = self.bounded, self.bound_mode, self.gamma
        S, Z = m.s_dim, m.z_dim
        pess, act = self._pessimistic(), self._policy_graph()

        def belief_step(mean: Tensor, cov: Tensor, u_in: Tensor, use_pol: Tensor, kp: Tensor, kd: Tensor,
                        keys: Tensor, tk: Tensor, t: Tensor, disc: Tensor, steps: Tensor, ret: Tensor,
                        alive: Tensor, fb: Tensor, lq: Tensor, lr: Tensor | None, Q: Tensor, R: Tensor,
                        lb: Tensor, ub: Tensor, gold: Tensor):
            # mean (S, R), cov (S, S, R): batch-last; u_in (R, U); keys, steps, ret, alive (R,);
            # tk (T, 3) the draws' tag keys per step, t () the step, disc () gamma^t; fb (R,) the rows that
            # needed an eager fallback so far
            dt = mean.dtype
            u = act(mean, u_in, use_pol, kp, kd)
            r = m.reward(mean.T, u)
            eye = _eye(S, mean)
            tk = tk.index_select(0, t.reshape(1))[0]  # (3,) this step's tag keys (no .item())
            # (1)-(3) the transition sample (belief_mdp.sample_transition with _chol_psd's Cholesky branch)
            zs = row_normals(keys, tk, (S, S, Z) if lr is not None else (S, S), dt, gold)  # (S, R), (S, R), (Z, R)
            z1, z2 = zs[0], zs[1]
            scale = torch.diagonal(cov, dim1=0, dim2=1).amax(-1).clamp_min(1.0)  # (R,)
            Lc, pd = _chol(cov + (1e-12 * scale) * eye)
            s = m.clamp_params((mean + _mm(Lc, z1.unsqueeze(1)).squeeze(1)).T)  # (R, S)
            s_next = m.clamp_params(m.dynamics(s, u) + _mv(lq, z2).T)
            o = m.observe(s_next, u).T  # (Z, R)
            if lr is not None:
                o = o + _mv(lr, zs[2])
            # EKF predict
            fm, F = _value_and_jac(m.dynamics, mean, u)  # (S, R), (S, S, R)
            pc = _sym(_mm(_mm(F, cov), _tr(F)) + Q.unsqueeze(-1))
            # EKF update (Joseph form), the gain by Cholesky of S
            hm, H = _value_and_jac(m.observe, fm, u)  # (Z, R), (Z, S, R)
            y = o - hm
            PHt = _mm(pc, _tr(H))  # (S, Z, R)
            Sv = _sym(_mm(H, PHt) + R.unsqueeze(-1))
            L, ok_s = _chol(Sv)
            Kt = _solve_upper_t(L, _solve_lower(L, _tr(PHt)))  # (Z, S, R)
            K = _tr(Kt)
            IKH = eye - _mm(K, H)
            nc = _sym(_mm(_mm(IKH, pc), _tr(IKH)) + _mm(_mm(K, R.unsqueeze(-1).expand(Z, Z, 1)), Kt))
            nm = fm + _mm(K, y.unsqueeze(1)).squeeze(1)
            if bound_mode != "none" and bounded:
                if bound_mode == "project":
                    for i in bounded:
                        nm = nm - nc[:, i] * _projection_coef(nm[i] - nm[i].clamp(lb[i], ub[i]), nc[i, i])
                nm = torch.minimum(torch.maximum(nm, lb.unsqueeze(-1)), ub.unsqueeze(-1))
            ok = _valid(nm, nc)
            ret, alive, fb = _bookkeeping(r, ok, pd & ok_s, steps, t, disc, gamma, ret, alive, fb,
                                          lambda: pess(mean, steps - t - 1))
            # contiguous batch-last outputs: the next step's inputs then match this graph's guards (a graph keeps
            # the eager strides of its outputs, and the model's batch-first results make them batch-first)
            mean = torch.where(alive, nm, mean).contiguous()
            cov = torch.where(alive, nc, cov).contiguous()
            return mean, cov, ret, alive, r, fb

        return belief_step

    def _make_state_step(self):
        m = self.planner.model
        gamma, S = self.gamma, m.s_dim
        pess, act = self._pessimistic(), self._policy_graph()

        def state_step(s: Tensor, u_in: Tensor, use_pol: Tensor, kp: Tensor, kd: Tensor, keys: Tensor,
                       tk: Tensor, t: Tensor, disc: Tensor, steps: Tensor, ret: Tensor, alive: Tensor, lq: Tensor,
                       gold: Tensor):
            # s (S, R) batch-last sampled states; the rest as in belief_step (tk (T, 1))
            u = act(s, u_in, use_pol, kp, kd)
            r = m.reward(s.T, u)
            live = (steps > t) & alive
            zero = torch.zeros_like(r)
            ret = ret + torch.where(live, disc * r, zero)
            z = row_normal(keys, tk.index_select(0, t.reshape(1))[0, 0], S, s.dtype, gold)  # (S, R)
            sn = m.clamp_params(m.dynamics(s.T, u) + _mv(lq, z).T).T
            ok = torch.isfinite(sn).all(0)
            broke = live & ~ok & (steps > t + 1)
            ret = ret + torch.where(broke, disc * gamma * pess(s, steps - t - 1), zero)
            alive = alive & ok
            s = torch.where(alive, sn, s).contiguous()
            return s, ret, alive

        return state_step

    def _while_loop(self):
        """torch's ``while_loop`` (compiled), a Python loop with its semantics (uncompiled: the tests' equality
        checks; the eager operator checks every iteration, 3-10x slower), or None (an older torch: the roll-out
        then calls the step graph once per step)."""
        try:
            from torch._higher_order_ops.while_loop import while_loop
        except ImportError:
            return None
        if self.compiled:
            return while_loop

        def py_while_loop(cond, body, carried):
            while bool(cond(*carried)):
                carried = body(*carried)
            return carried
        return py_while_loop

    def _make_entry_graphs(self):
        """(belief_step, belief_loop or None, expand_loop or None) for S, Z <= ``UNROLL``: the functions of
        :meth:`_make_belief_step`, :meth:`_make_loop` and :meth:`_make_expand_loop` (same arguments, same
        results), computed on entries (:mod:`._entries`): every value inside is a (R,) row tensor, so inductor
        fuses the step into one loop over the rows. The roll-out's ``while_loop`` carries one (S + S (S + 1) / 2 + 3,
        R) tensor: the mean's S entries, the covariance's upper triangle (every covariance the step writes is
        exactly symmetric, and roll-outs start from G's), the return, and the alive and fallback flags as 0.0 / 1.0.
        The step reads its rows (selects of the loop's input) and writes them with one stack: one carried buffer
        per iteration instead of 13 for the 1D model (inductor's C++ wrapper allocates every carried output and
        copies a handle per operand each iteration; measured side by side: docs/benchmarks.md, "Compiled planner: what each part buys")."""
        m = self.planner.model
        bounded, bound_mode, gamma = self.bounded, self.bound_mode, self.gamma
        S, Z, U = m.s_dim, m.z_dim, m.u_dim
        pos, vel = list(self.pos), list(self.vel)
        if len(pos) not in (1, U) or len(vel) not in (1, U):
            if self._pc:
                raise ValueError(f"the position controller's position/velocity indices: expected 1 or {U} (u_dim) "
                                 f"each, got {len(pos)} and {len(vel)}")
            pos, vel = pos[:1], vel[:1]  # another roll-out policy acts outside the graph: the controller is unused
        pos, vel = (pos * U if len(pos) == 1 else pos), (vel * U if len(vel) == 1 else vel)

        def gain(k: Tensor, j: int) -> Tensor:
            return k[j] if k.shape[0] > 1 else k[0]

        def act(x, u_in, use_pol, kp, kd) -> Tensor:
            cols = []
            for j in range(U):
                a = -gain(kp, j) * x[pos[j]] - gain(kd, j) * x[vel[j]]
                a = torch.maximum(torch.minimum(a, m.u_max[j]), -m.u_max[j])
                cols.append(torch.where(use_pol, a, u_in[:, j]))
            return torch.stack(cols).T  # (R, U), batch-last storage (E.batch_first)

        def pess(x, k: Tensor) -> Tensor:
            # the worst reward over the 2^U corners of the action box (as ``MCTSDPW._pessimistic``)
            xb, zero = E.batch_first(x), torch.zeros_like(x[0]).unsqueeze(1)
            rs = [m.reward(xb, zero + torch.stack([m.u_max[d] if (c >> d) & 1 else -m.u_max[d] for d in range(U)]))
                  for c in range(2 ** U)]
            kf = k.to(x[0].dtype)
            geo = kf if gamma == 1.0 else (1.0 - gamma ** kf) / (1.0 - gamma)
            return E.any_all(rs, torch.minimum) * geo

        def core(x, c, u_in, use_pol, kp, kd, keys, tk, t, disc, steps, ret, alive, fb, lq, lr, Q, Rn, lb, ub,
                 gold):
            # x: S entries (R,), c: S x S entries; the rest as in belief_step
            dt = x[0].dtype
            u = act(x, u_in, use_pol, kp, kd)
            r = m.reward(E.batch_first(x), u)
            tkt = tk.index_select(0, t.reshape(1))[0]  # (3,) this step's tag keys
            zs = row_normal_entries(keys, tkt, (S, S, Z) if lr is not None else (S, S), dt, gold)
            # (1)-(3) the transition sample
            jit = 1e-12 * E.any_all([c[i][i] for i in range(S)], torch.maximum).clamp_min(1.0)
            Lc, pd = E.chol([[c[i][j] + jit if i == j else c[i][j] for j in range(S)] for i in range(S)])
            s = E.cols(m.clamp_params(E.batch_first([x[i] + E.mv([Lc[i][:i + 1]], zs[0][:i + 1])[0]
                                                      for i in range(S)])))
            f = E.cols(m.dynamics(E.batch_first(s), u))
            s_next = E.cols(m.clamp_params(E.batch_first([a + b for a, b in zip(f, E.mv(E.mat(lq), zs[1]))])))
            o = E.cols(m.observe(E.batch_first(s_next), u))
            if lr is not None:
                o = [a + b for a, b in zip(o, E.mv(E.mat(lr), zs[2]))]
            # EKF predict
            fm, F = E.value_and_jac(m.dynamics, x, u)
            pc = E.sym(E.madd(E.mm(E.mm(F, c), E.tr(F)), E.mat(Q)))
            # EKF update (Joseph form), the gain by Cholesky of S
            hm, H = E.value_and_jac(m.observe, fm, u)
            y = [a - b for a, b in zip(o, hm)]
            Rm = E.mat(Rn)
            PHt = E.mm(pc, E.tr(H))  # (S, Z)
            L, ok_s = E.chol(E.sym(E.madd(E.mm(H, PHt), Rm)))
            Kt = E.solve_upper_t(L, E.solve_lower(L, E.tr(PHt)))  # (Z, S)
            K = E.tr(Kt)
            KH = E.mm(K, H)
            IKH = [[1.0 - KH[i][j] if i == j else -KH[i][j] for j in range(S)] for i in range(S)]
            nc = E.sym(E.madd(E.mm(E.mm(IKH, pc), E.tr(IKH)), E.mm(E.mm(K, Rm), Kt)))
            nm = [a + b for a, b in zip(fm, E.mv(K, y))]
            if bound_mode != "none" and bounded:
                if bound_mode == "project":
                    for i in bounded:
                        coef = _projection_coef(nm[i] - nm[i].clamp(lb[i], ub[i]), nc[i][i])
                        nm = [nm[k] - nc[k][i] * coef for k in range(S)]
                nm = [torch.minimum(torch.maximum(nm[k], lb[k]), ub[k]) for k in range(S)]
            ok = E.valid(nm, nc, VALID_ATOL)
            ret, alive, fb = _bookkeeping(r, ok, pd & ok_s, steps, t, disc, gamma, ret, alive, fb,
                                          lambda: pess(x, steps - t - 1))
            x = [torch.where(alive, a, b) for a, b in zip(nm, x)]
            c = [[torch.where(alive, a, b) for a, b in zip(ra, rb)] for ra, rb in zip(nc, c)]
            return x, c, ret, alive, r, fb

        def belief_step(mean, cov, *rest):
            x, c, ret, alive, r, fb = core(E.vec(mean), E.mat(cov), *rest)
            return E.stack_vec(x), E.stack_mat(c), ret, alive, r, fb

        while_loop = self._while_loop()
        if while_loop is None:
            return belief_step, None, None
        tri = [(i, j) for i in range(S) for j in range(i, S)]
        nx = S + len(tri)

        def pack(x, c) -> list:
            return [*x, *(c[i][j] for i, j in tri)]

        def unpack(xs):
            c = [[None] * S for _ in range(S)]
            for (i, j), v in zip(tri, xs[S:nx]):
                c[i][j] = c[j][i] = v
            return list(xs[:S]), c

        def stack_state(x, c, ret, alive, fb) -> Tensor:
            # (nx + 3, R): the mean's entries, the covariance's upper triangle, the return, alive and the fallback
            # flag (as 0.0 / 1.0: exact), one carried tensor (one allocation per iteration instead of nx + 3)
            return torch.stack([*pack(x, c), ret, alive.to(ret.dtype), fb.to(ret.dtype)])

        def unstack_state(state):
            xs = [state[i] for i in range(nx + 3)]
            x, c = unpack(xs)
            return x, c, xs[nx], xs[nx + 1] != 0, xs[nx + 2] != 0

        def loop(x, c, u_in, use_pol, kp, kd, keys, tk, horizon, discs, steps, ret, alive, fb, lq, lr, Q, Rn, lb,
                 ub, gold):
            def cond(t, state):
                return t < horizon

            def body(t, state):
                x, c, ret, alive, fb = unstack_state(state)
                x, c, ret, alive, _, fb = core(x, c, u_in, use_pol, kp, kd, keys, tk, t,
                                               discs.index_select(0, t.reshape(1))[0], steps, ret, alive, fb, lq,
                                               lr, Q, Rn, lb, ub, gold)
                return t + 1, stack_state(x, c, ret, alive, fb)

            t0 = torch.zeros((), dtype=torch.int64, device=x[0].device)
            out = while_loop(cond, body, (t0, stack_state(x, c, ret, alive, fb)))
            x, c, ret, alive, fb = unstack_state(out[1])
            return x, c, ret, alive, fb

        def belief_loop(mean, cov, *rest):
            x, c, ret, alive, fb = loop(E.vec(mean), E.mat(cov), *rest)
            return E.stack_vec(x), E.stack_mat(c), ret, alive, fb

        def expand_loop(mean, cov, u, u0, kp, kd, keys, tk_g, tk_r, horizon, discs, steps, lq, lr, Q, Rn, lb, ub,
                        gold):
            dt, dev = mean.dtype, mean.device
            t0 = torch.zeros((), dtype=torch.int64, device=dev)
            x, c, _, ok, r, fb = core(
                E.vec(mean), E.mat(cov), u, torch.zeros((), dtype=torch.bool, device=dev), kp, kd, keys, tk_g, t0,
                torch.ones((), dtype=dt, device=dev), torch.ones_like(steps),
                torch.zeros(steps.shape, dtype=dt, device=dev), torch.ones_like(steps, dtype=torch.bool),
                torch.zeros_like(steps, dtype=torch.bool), lq, lr, Q, Rn, lb, ub, gold)
            s_r = torch.where(ok, steps, torch.zeros_like(steps))
            _, _, ret, _, fb_r = loop(
                x, c, u0, torch.ones((), dtype=torch.bool, device=dev), kp, kd, keys, tk_r, horizon, discs, s_r,
                torch.zeros(steps.shape, dtype=dt, device=dev), torch.ones_like(ok), torch.zeros_like(ok), lq, lr,
                Q, Rn, lb, ub, gold)
            return E.stack_vec(x), E.stack_mat(c), r, ok, ret, fb | fb_r

        return belief_step, belief_loop, expand_loop

    def _make_loop(self, step, *, state: bool):
        """fn(..., horizon () int64, discs (T,), ...) -> the carried values after ``horizon`` calls of ``step``
        (the belief or state step) with t = 0, 1, ..., the discount gamma^t read from ``discs`` at t: a
        ``while_loop`` over the step, so a roll-out is one compiled call instead of one per step (each call's
        fixed overhead, ~0.1-0.3 ms on this CPU, was most of a small wave's roll-out). The step and its
        arithmetic are those of the per-step calls (used for any other roll-out policy, which acts outside the
        graph between steps)."""
        while_loop = self._while_loop()
        if while_loop is None:
            return None
        if state:
            def state_loop(s, u_in, use_pol, kp, kd, keys, tk, horizon, discs, steps, ret, alive, lq, gold):
                def cond(t, s, ret, alive):
                    return t < horizon

                def body(t, s, ret, alive):
                    s, ret, alive = step(s, u_in, use_pol, kp, kd, keys, tk, t,
                                         discs.index_select(0, t.reshape(1))[0], steps, ret, alive, lq, gold)
                    return t + 1, s, ret, alive

                t0 = torch.zeros((), dtype=torch.int64, device=s.device)
                return while_loop(cond, body, (t0, s, ret, alive))[1:]
            return state_loop

        def belief_loop(mean, cov, u_in, use_pol, kp, kd, keys, tk, horizon, discs, steps, ret, alive, fb,
                        lq, lr, Q, R, lb, ub, gold):
            def cond(t, mean, cov, ret, alive, fb):
                return t < horizon

            def body(t, mean, cov, ret, alive, fb):
                mean, cov, ret, alive, _, fb = step(
                    mean, cov, u_in, use_pol, kp, kd, keys, tk, t, discs.index_select(0, t.reshape(1))[0],
                    steps, ret, alive, fb, lq, lr, Q, R, lb, ub, gold)
                return t + 1, mean, cov, ret, alive, fb

            t0 = torch.zeros((), dtype=torch.int64, device=mean.device)
            return while_loop(cond, body, (t0, mean, cov, ret, alive, fb))[1:]
        return belief_loop

    @staticmethod
    def _make_expand_loop(step, loop):
        """fn(mean, cov, u, ...) -> (G's new mean (S, R), cov (S, S, R), reward (R,), valid (R,), the roll-out's
        return from the new belief for ``steps`` (0 where not valid) (R,), needs_eager (R,)): the expansion G (the
        belief step with the action given, at the tag keys ``tk_g``) and the position controller's roll-out
        from its result (the ``while_loop`` of :meth:`_make_loop`, tag keys ``tk_r``) in one compiled call."""
        def expand_loop(mean, cov, u, u0, kp, kd, keys, tk_g, tk_r, horizon, discs, steps, lq, lr, Q, R, lb, ub,
                        gold):
            dt = mean.dtype
            t0 = torch.zeros((), dtype=torch.int64, device=mean.device)
            nm, nc, _, ok, r, fb = step(
                mean, cov, u, torch.zeros((), dtype=torch.bool, device=mean.device), kp, kd, keys, tk_g, t0,
                torch.ones((), dtype=dt, device=mean.device), torch.ones_like(steps),
                torch.zeros(steps.shape, dtype=dt, device=mean.device), torch.ones_like(steps, dtype=torch.bool),
                torch.zeros_like(steps, dtype=torch.bool), lq, lr, Q, R, lb, ub, gold)
            s_r = torch.where(ok, steps, torch.zeros_like(steps))
            _, _, ret, _, fb_r = loop(
                nm, nc, u0, torch.ones((), dtype=torch.bool, device=mean.device), kp, kd, keys, tk_r, horizon,
                discs, s_r, torch.zeros(steps.shape, dtype=dt, device=mean.device), torch.ones_like(ok),
                torch.zeros_like(ok), lq, lr, Q, R, lb, ub, gold)
            return nm, nc, r, ok, ret, fb | fb_r
        return expand_loop

    # ---------------------------------------------------------------------------------------- calls
    def _scalar(self, v, dtype):
        """A cached 0-d tensor holding v (the step counter, the discount): data, never a recompile."""
        key = (v, dtype)
        x = self._t.get(key)
        if x is None:
            x = self._t[key] = torch.tensor(v, dtype=dtype, device=self.planner.model.device)
        return x

    def _gains(self, dt) -> tuple[Tensor, Tensor]:
        """(kp, kd) (U,): the position controller's gains (read once per plan call: ``MCTSDPW._per_call``; re-reading
        them cost two host syncs per compiled call), or zeros (unused) for another roll-out policy."""
        if self._pc:
            return self.planner._per_call("gains", self.planner.rollout_policy._gains)
        U = self.planner.model.u_dim
        z = self._t.get(("zeros", U, dt))
        if z is None:
            z = self._t[("zeros", U, dt)] = torch.zeros(U, dtype=dt, device=self.planner.model.device)
        return z, z

    def _policy(self, mean: Tensor, cov: Tensor | None, R: int):
        """(u_in (R, U), use_pol () bool, kp, kd) for the graph: the controller's gains, or the action of any
        other roll-out policy computed here from the batch-first mean (R, S) and cov (R, S, S)."""
        p, dt = self.planner, mean.dtype
        U = p.model.u_dim
        if self._pc:
            kp, kd = self._gains(dt)
            z = self._t.get(("u0", R, U, dt))
            if z is None:
                if len(self._t) > 256:
                    self._t.clear()
                z = self._t[("u0", R, U, dt)] = torch.zeros(R, U, dtype=dt, device=mean.device)
            return z, self._scalar(True, torch.bool), kp, kd
        with torch.no_grad():
            u = p.rollout_policy.action(mean) if cov is None else p.rollout_policy.action(mean, cov)
        return u.contiguous(), self._scalar(False, torch.bool), *self._gains(dt)

    def _consts(self):
        """(lq, lr, Q, R, lb, ub, gold): the noise factors, noise covariances, bounds (read once per plan call:
        ``MCTSDPW._per_call``) and the hash table."""
        p = self.planner

        def read():
            lq, lr = p.mdp._noise_factors()
            Q, R, _, lb, ub = p.mdp.filter._noise()
            return lq, lr, Q, R, lb, ub
        return (*p._per_call("noise", read), self._gold)

    def _call(self, name: str, fn, rows: tuple[int, ...], args: tuple):
        """fn(*args); at the first call of each graph, the row dimension (the last of the arguments at
        positions ``rows``) is marked dynamic, so one graph serves every row count (and step-table length)."""
        if torch.is_grad_enabled():  # the search is not differentiated (a graph would compile a backward too)
            with torch.no_grad():
                return self._call(name, fn, rows, args)
        with subgraph_buffers_fix():  # a compile inside (the first call, a recompile) writes no dead allocations
            if name not in self._marked:
                for i in rows:
                    torch._dynamo.mark_dynamic(args[i], args[i].ndim - 1 if i in self._last[name] else 0)
                out = fn(*args)
                self._marked.add(name)
                return out
            return fn(*args)

    _last = {"belief": (0, 1), "state": (0,), "belief_loop": (0, 1), "state_loop": (0,), "expand_loop": (0, 1)}
    # (arguments whose row dimension is the last)

    def _belief(self, *args):
        # rows: mean, cov (last dim), u_in, keys, tk (the step table), steps, ret, alive, fb
        return self._call("belief", self._belief_fn, (0, 1, 2, 6, 7, 10, 11, 12, 13), args)

    def _state(self, *args):
        # rows: s (last dim), u_in, keys, tk, steps, ret, alive
        return self._call("state", self._state_fn, (0, 1, 5, 6, 9, 10, 11), args)

    def _belief_loop(self, *args):
        # rows: as _belief; the discount table (position 9) is marked too (its length follows the horizon)
        return self._call("belief_loop", self._belief_loop_fn, (0, 1, 2, 6, 7, 9, 10, 11, 12, 13), args)

    def _state_loop(self, *args):
        return self._call("state_loop", self._state_loop_fn, (0, 1, 5, 6, 8, 9, 10, 11), args)

    def _expand_loop(self, *args):
        # rows: mean, cov (last dim), u, u0, keys, the roll-out's step table tk_r, the discounts, steps
        return self._call("expand_loop", self._expand_loop_fn, (0, 1, 2, 3, 6, 8, 10, 11), args)

    @staticmethod
    def _pad(*xs: Tensor) -> tuple[Tensor, ...]:
        """Rows padded from 1 to 2 (a copy of row 0): dynamo specialises size 1, which would recompile."""
        return tuple(torch.cat([x, x[:1]]) for x in xs)

    @staticmethod
    def _soa(mean: Tensor, cov: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """Batch-first (R, S), (R, S, S) -> contiguous batch-last (S, R), (S, S, R)."""
        return mean.T.contiguous(), (cov.permute(1, 2, 0).contiguous() if cov is not None else None)

    def _key_table(self, key: tuple, make) -> Tensor:
        """The int64 tag-key table ``make()`` (a list of rows), cached under ``key``: the tables depend only on the
        tags (never on the rows' keys), so every plan call after the first reuses them (a wave's tags are
        (purpose, wave number)); at most ``_KEY_TABLES_MAX`` are kept."""
        tabs = self.__dict__.setdefault("_key_tables", {})
        x = tabs.get(key)
        if x is None:
            if len(tabs) >= self._KEY_TABLES_MAX:
                tabs.clear()
            x = tabs[key] = torch.tensor(make(), dtype=torch.int64, device=self.planner.model.device)
        return x

    _KEY_TABLES_MAX = 8192

    def _expand_keys(self, tag: tuple[int, ...]) -> Tensor:
        """(2, 3) int64: G's tag keys of ``tag + (j,)``, j = 1, 2, 3 (its step 0), twice (a table of one row
        would be specialised by dynamo)."""
        return self._key_table(("g", tag), lambda: [[_tag_key(tag + (j,)) for j in (1, 2, 3)]] * 2)

    def expand(self, mean: Tensor, cov: Tensor, u: Tensor, keys: Tensor, tag: tuple[int, ...]):
        """G(b, u) on R rows with the draws at ``tag``: (new mean (R, S) = mean where invalid, new cov, reward
        (R,), valid (R,), needs_eager (R,) bool: the rows that needed an eager fallback)."""
        R, dt, dev = mean.shape[0], mean.dtype, mean.device
        pad = R == 1
        if pad:
            mean, cov, u, keys = self._pad(mean, cov, u, keys)
        Rp = mean.shape[0]
        tk = self._expand_keys(tag)
        kp, kd = self._gains(dt)  # the roll-out's gains (unused here: the action is given)
        mT, cT = self._soa(mean, cov)
        nm, nc, _, ok, r, fb = self._belief(
            mT, cT, u, self._scalar(False, torch.bool), kp, kd, keys, tk, self._scalar(0, torch.int64),
            self._scalar(1.0, dt), torch.ones(Rp, dtype=torch.int64, device=dev),
            torch.zeros(Rp, dtype=dt, device=dev), torch.ones(Rp, dtype=torch.bool, device=dev),
            torch.zeros(Rp, dtype=torch.bool, device=dev), *self._consts())
        nm, nc = nm.T, nc.permute(2, 0, 1)
        if pad:
            nm, nc, ok, r, fb = nm[:1], nc[:1], ok[:1], r[:1], fb[:1]
        return nm.contiguous(), nc.contiguous(), r, ok, fb

    @property
    def fused_expansion(self) -> bool:
        """True when :meth:`expand_rollout` applies: the expansion and the belief roll-out both compiled and the
        roll-out policy the position controller (acting inside the graph)."""
        return self.belief_graph and self.belief_rollout and self._pc and self._looped

    def _step_table(self, tag: tuple[int, ...], horizon: int, js: tuple[int, ...]) -> Tensor:
        """(max(horizon, 2), len(js)) int64: the tag keys of ``tag + (t, j)`` (``tag + (t,)`` for j < 0) for
        t < max(horizon, 2) (at least two rows: a size-1 dimension is specialised by dynamo and would compile
        again)."""
        def make():
            h0 = _tag_key(tag)  # the tag's prefix key, continued per step and draw (the same keys)
            hts = [_tag_key((t,), h0) for t in range(max(horizon, 2))]
            return [[ht if j < 0 else _tag_key((j,), ht) for j in js] for ht in hts]
        return self._key_table(("steps", tag, max(horizon, 2), js), make)

    def expand_rollout(self, mean: Tensor, cov: Tensor, u: Tensor, keys: Tensor, tag: tuple[int, ...],
                       steps: Tensor, rollout_tag: tuple[int, ...]):
        """:meth:`expand` then :meth:`rollout` from its new beliefs (for ``steps`` where the new belief is
        valid, 0 steps elsewhere) in one compiled call: (new mean (R, S) (the parent's where invalid), new cov,
        reward (R,), valid (R,), roll-out return (R,), needs_eager (R,): rows that needed an eager fallback in
        G or in a live roll-out step; redo both for them). Only when :attr:`fused_expansion`."""
        R, dt, dev = mean.shape[0], mean.dtype, mean.device
        pad = R == 1
        if pad:
            mean, cov, u, keys, steps = self._pad(mean, cov, u, keys, steps)
        Rp = mean.shape[0]
        horizon = int(steps.max()) if steps.numel() else 0
        tk_g = self._expand_keys(tag)
        tk_r = self._step_table(rollout_tag, horizon, (1, 2, 3))
        u0, _, kp, kd = self._policy(mean, None, Rp)
        mT, cT = self._soa(mean, cov)
        lq, lr, Q, Rm, lb, ub, gold = self._consts()
        nm, nc, r, ok, ret, fb = self._expand_loop(
            mT, cT, u, u0, kp, kd, keys, tk_g, tk_r, self._scalar(horizon, torch.int64),
            self._discount_table(horizon, dt), steps, lq, lr, Q, Rm, lb, ub, gold)
        nm, nc = nm.T, nc.permute(2, 0, 1)
        if pad:
            nm, nc, r, ok, ret, fb = nm[:1], nc[:1], r[:1], ok[:1], ret[:1], fb[:1]
        return nm.contiguous(), nc.contiguous(), r, ok, ret, fb

    def rollout(self, mean: Tensor, cov: Tensor | None, steps: Tensor, keys: Tensor, tag: tuple[int, ...],
                horizon: int, state: bool = False) -> tuple[Tensor, Tensor]:
        """(discounted return (R,), needs_eager (R,) bool: rows that needed an eager fallback in some live step)
        of ``horizon`` compiled steps from mean (R, S), cov
        (R, S, S) (``state``: mean holds the sampled states, cov is None), the draws at ``tag + (t, j)``."""
        R, dt, dev = mean.shape[0], mean.dtype, mean.device
        pad = R == 1
        if pad:
            mean, keys, steps = self._pad(mean, keys, steps)
            cov = self._pad(cov)[0] if cov is not None else None
        Rp = mean.shape[0]
        ret = torch.zeros(Rp, dtype=dt, device=dev)
        alive = torch.ones(Rp, dtype=torch.bool, device=dev)
        fb = torch.zeros(Rp, dtype=torch.bool, device=dev)  # rows that needed a fallback in some step
        lq, lr, Q, Rm, lb, ub, gold = self._consts()
        tks = self._step_table(tag, horizon, (-1,) if state else (1, 2, 3))  # indexed by t inside the graph
        mT, cT = self._soa(mean, cov)
        # (dynamo's skip_guard_eval_unsafe stance for steps 1.. was measured: no gain beyond noise, not used)
        if self._pc:  # the controller's gains and the (unused) action input: the same for every step
            u_in, use_pol, kp, kd = self._policy(mean, None, Rp)
        if self._pc and self._looped:
            hz, dtab = self._scalar(horizon, torch.int64), self._discount_table(horizon, dt)
            if state:
                mT, ret, alive = self._state_loop(mT, u_in, use_pol, kp, kd, keys, tks, hz, dtab, steps, ret,
                                                  alive, lq, gold)
            else:
                mT, cT, ret, alive, fb = self._belief_loop(mT, cT, u_in, use_pol, kp, kd, keys, tks, hz, dtab,
                                                           steps, ret, alive, fb, lq, lr, Q, Rm, lb, ub, gold)
            return (ret[:1] if pad else ret), (fb[:1] if pad else fb)
        discs = self._discounts(horizon, dt)  # one step call per step: gamma^t passed in
        for t in range(horizon):
            if not self._pc:  # another roll-out policy acts outside the graph, on batch-first views
                u_in, use_pol, kp, kd = self._policy(mT.T, None if state else cT.permute(2, 0, 1), Rp)
            tt = self._scalar(t, torch.int64)
            if state:
                mT, ret, alive = self._state(mT, u_in, use_pol, kp, kd, keys, tks, tt, discs[t], steps, ret,
                                             alive, lq, gold)
            else:
                mT, cT, ret, alive, _, fb = self._belief(mT, cT, u_in, use_pol, kp, kd, keys, tks, tt, discs[t],
                                                         steps, ret, alive, fb, lq, lr, Q, Rm, lb, ub, gold)
        return (ret[:1] if pad else ret), (fb[:1] if pad else fb)

    def _discount_table(self, horizon: int, dtype) -> Tensor:
        """(max(horizon, 2),) the values of :meth:`_discounts` as one tensor (the loop graph reads gamma^t at t)."""
        key = ("disc_table", max(horizon, 2), dtype)
        d = self._t.get(key)
        if d is None:
            d = self._t[key] = torch.stack(self._discounts(max(horizon, 2), dtype)[:max(horizon, 2)])
        return d

    def _discounts(self, horizon: int, dtype) -> list[Tensor]:
        """0-d tensors gamma^t for t < horizon, by repeated multiplication as the eager loop computes them."""
        key = ("disc", dtype)
        d = self._t.get(key)
        if d is None or len(d) < horizon:
            vals, x = [], 1.0
            for _ in range(max(horizon, 64)):
                vals.append(x)
                x *= self.gamma
            d = self._t[key] = [torch.tensor(v, dtype=dtype, device=self.planner.model.device) for v in vals]
        return d
