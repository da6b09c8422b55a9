"""torchbamdp.runtime: which allocator serves malloc (recorded by benchmarks and run logs)."""

import glob
import os
import subprocess
import sys

import pytest

from torchbamdp.runtime import malloc_library

_LIBC = "7f0000000000-7f0000001000 r-xp 00000000 08:01 123 /usr/lib/x86_64-linux-gnu/libc.so.6\n"


def test_the_allocator_is_read_from_the_mapped_libraries():
    assert malloc_library(_LIBC) == "system"
    tc = "7f0000002000-7f0000003000 r-xp 00000000 08:01 124 /usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4.5.10\n"
    assert malloc_library(_LIBC + tc) == "tcmalloc"
    je = "7f0000004000-7f0000005000 r-xp 00000000 08:01 125 /opt/lib/libjemalloc.so.2\n"
    assert malloc_library(je + _LIBC) == "jemalloc"
    # a directory named like an allocator is not the allocator; anonymous mappings have no path
    assert malloc_library(_LIBC + "7f0000006000-7f0000007000 r-xp 0 08:01 9 /home/tcmalloc/libfoo.so\n"
                          + "7f0000008000-7f0000009000 rw-p 00000000 00:00 0 \n") == "system"


def _in_child(env_preload):
    env = {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}
    if env_preload:
        env["LD_PRELOAD"] = env_preload
    out = subprocess.run([sys.executable, "-c", "from torchbamdp.runtime import malloc_library as m; print(m())"],
                         env=env, capture_output=True, text=True, timeout=60, check=True)
    return out.stdout.strip()


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="Linux only")
def test_a_preloaded_allocator_is_seen_and_none_otherwise():
    assert _in_child(None) == "system"
    libs = sorted(glob.glob("/usr/lib/*/libtcmalloc*.so*") + glob.glob("/usr/lib/*/libjemalloc.so*"))
    if not libs:
        pytest.skip("no tcmalloc or jemalloc installed")
    expect = "tcmalloc" if "tcmalloc" in os.path.basename(libs[0]) else "jemalloc"
    assert _in_child(libs[0]) == expect
