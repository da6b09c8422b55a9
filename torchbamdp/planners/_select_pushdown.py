"""An inductor graph pass for the entry-wise belief graphs: entries are read from their sources, not from stacks.

The entry-wise step (:mod:`._entries`) holds every value as a (R,) row tensor, but the model's functions take and
return batch-first (R, S) tensors, so the traced graph still stacks entries into (S, R) / (R, S) tensors and
reads them back: ``select(clone(permute(cat([a, b, c]))), 1, k)`` for a model input, ``select(stack([...], -1), 1,
k)`` for a model output, ``select(add(select_scatter(zeros, g0, 1, 0), select_scatter(zeros, g1, 1, 1), ...), 1,
k)`` for the reverse-mode Jacobians' gradients, ``sum(x, -1)`` over 2 or 3 entries in the reward. Inductor
lowers each stack to a real concatenation (a buffer written by its own loop nest, with stride S when it is
batch-first), and every value computed before such a barrier and read after it is stored in a buffer of its
own: 22 loop nests per roll-out step in torch 2.13 (docs/benchmarks.md, "Compiled planner: what each part buys"; most of the 73 buffers
allocated per step were a separate wrapper bug, :mod:`._inductor_fixes`).

:class:`SelectPushdown` rewrites the post-grad graph until no rule applies: a ``select`` of a stack, a
transposition, a copy, a slice, a scatter, a broadcast, a constant or a pointwise operation becomes the
corresponding ``select`` of its inputs (pushed down to where the entry is computed), and a ``sum`` / ``amax`` /
``amin`` over a small static dimension becomes a chain of two-operand adds / maxima / minima of its entries; the
stacks left without readers are removed. Every rule is an identity of the values (the same operations on the
same entries; only a small reduction's order becomes left to right), so the graph computes what it did, and
inductor then fuses the step into a few loop nests over the rows.

Registered as ``post_grad_custom_pre_pass`` in :data:`~torchbamdp.planners._compiled_rollout.ENTRYWISE_OPTIONS`;
:meth:`SelectPushdown.uuid` (a hash of this file) keys inductor's on-disk cache, so a changed pass compiles
afresh and an unchanged one loads.
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import torch
import torch.fx as fx
try:
    from torch._inductor.custom_graph_pass import CustomGraphPass
    from torch.fx.experimental.symbolic_shapes import statically_known_true
except ImportError:  # pragma: no cover - a torch without custom passes: the graphs compile without this one
    CustomGraphPass = None

from ._inductor_fixes import FIX_VERSION

__all__ = ["SelectPushdown", "push_selects", "MAX_ENTRIES", "pass_options"]

aten = torch.ops.aten

#: Static dimensions up to this size are read entry by entry (selects pushed through them, reductions unrolled).
MAX_ENTRIES = 16

_REDUCTIONS = {aten.sum.dim_IntList: aten.add.Tensor, aten.amax.default: aten.maximum.default,
               aten.amin.default: aten.minimum.default}


def _val(x):
    return x.meta.get("val") if isinstance(x, fx.Node) else None


def _static(n) -> int | None:
    """n as an int when it is one (a static size, or a symbol the shape environment has specialised), else
    None (a symbolic size)."""
    if isinstance(n, int):
        return n
    try:
        return n.node.maybe_as_int()
    except Exception:  # pragma: no cover - another torch
        return None


def _same_shape(a, b) -> bool:
    return len(a) == len(b) and all(statically_known_true(x == y) for x, y in zip(a, b))


class _Rewriter:
    def __init__(self, graph: fx.Graph):
        self.graph = graph
        self.mode = None
        for n in graph.nodes:
            v = _val(n)
            if isinstance(v, torch.Tensor) and hasattr(v, "fake_mode"):
                self.mode = v.fake_mode
                break

    # ------------------------------------------------------------------ node construction
    def make(self, target, args, kwargs=None):
        """A new node (inserted at the graph's current insertion point) with its fake value computed."""
        kwargs = kwargs or {}
        node = self.graph.call_function(target, tuple(args), kwargs)
        fa, fk = fx.node.map_arg((tuple(args), kwargs), lambda n: n.meta["val"])
        with self.mode:
            node.meta["val"] = target(*fa, **fk)
        return node

    def select(self, x, d: int, i: int):
        """select(x, d, i) for a node or a python scalar (unchanged: it has no dimension d)."""
        if not isinstance(x, fx.Node):
            return x
        return self.make(aten.select.int, (x, d, i))

    # ------------------------------------------------------------------ rules
    def push(self, node: fx.Node):
        """The replacement of ``node`` (a select or a small reduction), or None when no rule applies."""
        if node.target is aten.select.int:
            x, d, i = node.args
            if not isinstance(x, fx.Node) or not isinstance(_val(x), torch.Tensor):
                return None
            nd = _val(x).ndim
            d = d % nd
            size = _static(_val(x).shape[d])
            if size is None or size > MAX_ENTRIES or not isinstance(i, int):
                return None
            return self.push_select(x, d, i % size)
        if node.target in _REDUCTIONS:
            return self.unroll_reduction(node)
        return None

    def unroll_reduction(self, node: fx.Node):
        x = node.args[0]
        dims = node.args[1] if len(node.args) > 1 else node.kwargs.get("dim")
        keep = node.args[2] if len(node.args) > 2 else node.kwargs.get("keepdim", False)
        if keep or (set(node.kwargs) - {"dim", "keepdim"}) or not isinstance(_val(x), torch.Tensor):
            return None
        if isinstance(dims, int):
            dims = [dims]
        if not dims or len(dims) != 1:
            return None
        v = _val(x)
        d = dims[0] % v.ndim
        n = _static(v.shape[d])
        if n is None or n > MAX_ENTRIES or n == 0:
            return None
        if node.target is aten.sum.dim_IntList and v.dtype != node.meta["val"].dtype:
            return None  # an integer sum promotes: not an add of its entries
        op = _REDUCTIONS[node.target]
        acc = self.select(x, d, 0)
        for k in range(1, n):
            acc = self.make(op, (acc, self.select(x, d, k)))
        return acc

    def push_select(self, x: fx.Node, d: int, i: int):
        t, a = x.target, x.args
        vx = _val(x)
        if t in (aten.clone.default, aten.alias.default) and not (set(x.kwargs) - {"memory_format"}):
            return self.select(a[0], d, i)
        if t is aten.permute.default:
            perm = [p % vx.ndim for p in a[1]]
            e = perm[d]
            rest = [p - (p > e) for p in perm if p != e]
            y = self.select(a[0], e, i)
            return y if rest == list(range(len(rest))) else self.make(aten.permute.default, (y, rest))
        if t is aten.cat.default:
            pieces = a[0]
            cd = (a[1] if len(a) > 1 else x.kwargs.get("dim", 0)) % vx.ndim
            if cd != d:
                return None
            off = 0
            for p in pieces:
                n = _static(_val(p).shape[cd]) if _val(p).ndim == vx.ndim else None
                if n is None:
                    return None
                if off <= i < off + n:
                    return self.select(p, d, i - off)
                off += n
            return None
        if t in (aten.reshape.default, aten.view.default):
            return self._push_reshape(x, d, i)
        if t is aten.unsqueeze.default:
            ud = a[1] % vx.ndim
            if d == ud:
                return a[0]
            if d < ud:
                return self.make(aten.unsqueeze.default, (self.select(a[0], d, i), ud - 1))
            return self.make(aten.unsqueeze.default, (self.select(a[0], d - 1, i), ud))
        if t is aten.select_scatter.default:
            base, src, sd, k = a
            sd %= vx.ndim
            n_sd = _static(vx.shape[sd])
            if n_sd is not None:  # (always when d == sd: push checked dimension d; a symbolic one keeps k as it is)
                k %= n_sd
            if d == sd:
                return src if i == k else self.select(base, d, i)
            d2, sd2 = (d, sd - 1) if d < sd else (d - 1, sd)
            return self.make(aten.select_scatter.default, (self.select(base, d, i), self.select(src, d2, i), sd2, k))
        if t is aten.slice_scatter.default:
            base, src = a[0], a[1]
            sd = (a[2] if len(a) > 2 else 0) % vx.ndim
            start, end, step = (list(a[3:6]) + [None, None, 1][len(a[3:6]):])
            if (start is None or (isinstance(start, int) and start == 0)) and isinstance(step, int) and step == 1 \
                    and _same_shape(list(_val(src).shape), list(vx.shape)):
                return self.select(src, d, i)  # the scatter covers the whole tensor: the value is src
            if sd != d:
                return self.make(aten.slice_scatter.default,
                                 (self.select(base, d, i), self.select(src, d, i), sd - (sd > d)) + tuple(a[3:]))
            n = _static(vx.shape[d])
            start, end = (0 if start is None else start), (n if end is None else end)
            if not all(isinstance(q, int) for q in (start, end, step)) or step != 1:
                return None
            start, end = self._norm(start, n), self._norm(end, n)
            return self.select(src, d, i - start) if start <= i < end else self.select(base, d, i)
        if t is aten.slice.Tensor:
            y = a[0]
            sd = (a[1] if len(a) > 1 else 0) % vx.ndim
            start = a[2] if len(a) > 2 else None
            step = a[4] if len(a) > 4 else 1
            if sd == d:
                n = _static(_val(y).shape[d])
                start = 0 if start is None else start
                if n is None or not isinstance(start, int) or not isinstance(step, int) or step < 1:
                    return None
                return self.select(y, d, self._norm(start, n) + i * step)
            return self.make(aten.slice.Tensor, (self.select(y, d, i), sd - (sd > d)) + tuple(a[2:]))
        if t is aten.full.default:
            shape = list(a[0])
            return self.make(aten.full.default, (shape[:d] + shape[d + 1:],) + tuple(a[1:]), dict(x.kwargs))
        if t is aten.expand.default:
            y, shape = a[0], list(a[1])
            vy = _val(y)
            lead = len(shape) - vy.ndim
            new_shape = shape[:d] + shape[d + 1:]
            if d < lead:
                z = y
            else:
                e = d - lead
                z = self.select(y, e, 0 if _static(vy.shape[e]) == 1 else i)
            if not any(isinstance(s, int) and s == -1 for s in new_shape) and \
                    _same_shape(list(_val(z).shape), new_shape):
                return z
            return self.make(aten.expand.default, (z, new_shape))
        if isinstance(t, torch._ops.OpOverload) and torch.Tag.pointwise in t.tags \
                and torch.Tag.nondeterministic_seeded not in t.tags:
            nd = vx.ndim

            def sel(arg):
                va = _val(arg)
                if not isinstance(va, torch.Tensor):
                    return arg
                lead = nd - va.ndim
                if d < lead:
                    return arg
                e = d - lead
                return self.select(arg, e, 0 if _static(va.shape[e]) == 1 else i)
            args = [sel(q) for q in a]
            kwargs = {k: sel(v) for k, v in x.kwargs.items()}
            return self.make(t, args, kwargs)
        return None

    def _push_reshape(self, x: fx.Node, d: int, i: int):
        """A reshape that only adds a size-1 dimension at d, or the (n, R) view of a 1-D cat of n (R,) pieces."""
        y = x.args[0]
        vx, vy = _val(x), _val(y)
        shape = list(vx.shape)
        if _static(shape[d]) == 1 and _same_shape(list(vy.shape), shape[:d] + shape[d + 1:]):  # (no guard on R)
            return y
        if d == 0 and vx.ndim == 2 and vy.ndim == 1 and y.target is aten.cat.default:
            cd = (y.args[1] if len(y.args) > 1 else 0)
            pieces = y.args[0]
            if cd in (0, -1) and len(pieces) == _static(shape[0]) and \
                    all(_same_shape(list(_val(p).shape), shape[1:]) for p in pieces):
                return pieces[i]
        return None

    @staticmethod
    def _norm(k: int, n: int) -> int:
        if k < 0:
            k += n
        return max(0, min(k, n))


def push_selects(graph: fx.Graph) -> int:
    """Apply the rules of :class:`SelectPushdown` to ``graph`` until none applies; returns the rewrites made."""
    rw = _Rewriter(graph)
    if rw.mode is None:
        return 0
    done = 0
    while True:
        changed = 0
        for node in list(graph.nodes):
            if node.op != "call_function" or (node.target is not aten.select.int and node.target not in _REDUCTIONS):
                continue
            with graph.inserting_before(node):
                new = rw.push(node)
            if not isinstance(new, fx.Node) or new is node:
                continue
            vn, vo = _val(new), _val(node)
            if not (isinstance(vn, torch.Tensor) and vn.dtype == vo.dtype
                    and _same_shape(list(vn.shape), list(vo.shape))):
                raise AssertionError(f"select pushdown changed {node} ({vo.shape}, {vo.dtype}) into "
                                     f"{new} ({getattr(vn, 'shape', None)}, {getattr(vn, 'dtype', None)})")
            node.replace_all_uses_with(new)
            graph.erase_node(node)
            changed += 1
        graph.eliminate_dead_code()
        done += changed
        if not changed:
            return done


class SelectPushdown(CustomGraphPass if CustomGraphPass is not None else object):
    """Inductor's ``post_grad_custom_pre_pass`` for the entry-wise belief graphs (see the module docstring)."""

    def __call__(self, graph: fx.Graph) -> None:
        try:
            push_selects(graph)
        except Exception as e:  # a rule met an op it cannot read: keep the rewrites made (each one complete)
            graph.eliminate_dead_code()
            warnings.warn(f"torchbamdp: the select pushdown pass stopped early ({type(e).__name__}: {e}); the "
                          "graph compiles as it is", RuntimeWarning, stacklevel=2)

    def uuid(self):
        return _UUID


# inductor's cache key of the pass: this file as imported, the C++ wrapper fix the graphs compile under (it
# changes the generated code, not the graph) and torch's version
_UUID = hashlib.sha256(Path(__file__).read_bytes() + FIX_VERSION.encode() + torch.__version__.encode()).hexdigest()


def pass_options() -> dict:
    """The inductor setting that installs :class:`SelectPushdown` (empty on a torch without custom passes)."""
    return {"post_grad_custom_pre_pass": SelectPushdown()} if CustomGraphPass is not None else {}
