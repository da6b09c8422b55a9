"""Facts about the running process that change measured speed: which memory allocator serves ``malloc``.

The compiled roll-out loop allocates and frees ~30 small buffers per step (inductor's C++ wrapper, one per
intermediate of the step); with glibc's allocator that churn is ~a quarter of a 1D plan call at B = 1 (perf), and
preloading tcmalloc or jemalloc (``LD_PRELOAD``, set before the process starts) made B = 1 plan calls 1.2-1.7x
faster here, side by side (docs/benchmarks.md, "Compiled planner: what each part buys"). Benchmarks and run logs record :func:`malloc_library` so that
their timings say which allocator produced them.
"""

from __future__ import annotations

import os

__all__ = ["malloc_library", "KNOWN_ALLOCATORS"]

#: Allocators recognised in the process's mapped libraries, by the substring of the library's file name.
KNOWN_ALLOCATORS = ("tcmalloc", "jemalloc", "mimalloc")


def malloc_library(maps: str | None = None) -> str:
    """The ``malloc`` this process uses: ``"tcmalloc"``, ``"jemalloc"`` or ``"mimalloc"`` when one of them is
    mapped into the process (preloaded, or linked by the executable), else ``"system"`` (the C library's own).

    Args:
        maps: the text of ``/proc/self/maps`` (read when None); ``"unknown"`` where it cannot be read (not Linux).
    """
    if maps is None:
        try:
            with open("/proc/self/maps", encoding="utf-8", errors="replace") as f:
                maps = f.read()
        except OSError:
            return "unknown"
    names = {os.path.basename(line.split()[-1]) for line in maps.splitlines() if "/" in line}
    for lib in KNOWN_ALLOCATORS:
        if any(n.startswith("lib" + lib) for n in names):
            return lib
    return "system"
