"""A work-around for torch inductor's C++ wrapper, active only while torchbamdp's compiled steps run.

With ``cpp_wrapper``, inductor inlines a ``while_loop`` body's code into the parent graph's wrapper
(``GraphLowering.codegen_subgraph``). A buffer that the body's fused kernel computes and consumes itself is
removed from the kernel (``Kernel.remove_kernel_local_buffers`` adds it to the *body's*
``GraphLowering.removed_buffers``), but its allocation line was already written, and the wrapper's memory
planning (``AllocateLine.plan``, ``FreeIfNotReusedLine.plan``) drops the lines of removed buffers by asking
``V.graph.removed_buffers`` - the *parent* graph's - so the allocation stays: measured in torch 2.13 on the 1D
roll-out, 64 buffers allocated per loop iteration of which the kernel touches 18 (docs/benchmarks.md,
"Compiled planner: what each part buys"). :func:`subgraph_buffers_fix` makes a body's removed buffers known to its parent after the body's
code is generated (their names carry the body's prefix, so nothing else is affected); the generated code then
allocates only what its kernels use. It changes no value, only which dead allocations are written.

The wrapper around ``GraphLowering.codegen_subgraph`` is installed once and does nothing unless the calling
thread is inside :func:`subgraph_buffers_fix` (``CompiledRollout._call``), so torch's behaviour for other code in
the process is unchanged. On a torch without that method nothing is installed.
"""

from __future__ import annotations

import threading

__all__ = ["subgraph_buffers_fix", "FIX_VERSION"]

#: Part of the inductor cache key of the graphs compiled under the fix (``SelectPushdown.uuid``).
FIX_VERSION = "codegen_subgraph-removed-buffers-1"

_state = threading.local()
_installed = False


def _install() -> None:
    global _installed
    _installed = True
    try:
        from torch._inductor.graph import GraphLowering
    except Exception:  # pragma: no cover - no inductor
        return
    orig = getattr(GraphLowering, "codegen_subgraph", None)
    if orig is None:  # pragma: no cover - another torch
        return

    def codegen_subgraph(self, parent_graph, *args, **kwargs):
        out = orig(self, parent_graph, *args, **kwargs)
        if getattr(_state, "depth", 0) > 0:
            removed = getattr(self, "removed_buffers", None)
            if removed is not None and hasattr(parent_graph, "removed_buffers"):
                parent_graph.removed_buffers |= removed
        return out

    codegen_subgraph.__wrapped__ = orig
    codegen_subgraph.__doc__ = orig.__doc__
    GraphLowering.codegen_subgraph = codegen_subgraph


class _Fix:
    __slots__ = ()

    def __enter__(self):
        if not _installed:
            _install()
        _state.depth = getattr(_state, "depth", 0) + 1
        return self

    def __exit__(self, *exc):
        _state.depth -= 1
        return False


_FIX = _Fix()


def subgraph_buffers_fix() -> _Fix:
    """A context manager: while active in this thread, inductor's inlined subgraphs hand their removed buffers
    to the parent graph (see the module docstring). Re-entrant, and cheap to enter (every compiled call does)."""
    return _FIX
