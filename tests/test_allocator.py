"""map_large_blocks: with the threshold fixed, a large block gets its own mapping and leaves the
process when freed; without it, glibc's risen threshold puts the same block in its heap. And
exec_with_malloc_tunables: started again with glibc's tunables, a process's mapped blocks get huge
pages, and its freed small chunks go back to the heap instead of into the per-thread cache."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from omm_pem.allocator import (
    HUGEPAGE_TUNABLE,
    MAX_MMAP_THRESHOLD_MB,
    TCACHE_TUNABLE,
    _glibc,
    _glibc_version,
    glibc_malloc,
    hugepage_mode,
    hugepage_setting,
    hugepage_tunables,
    malloc_tunables,
    map_large_blocks,
    tcache_setting,
)

glibc = pytest.mark.skipif(not glibc_malloc(), reason="the C library is not glibc")

# In a fresh process: free a 16 MB tensor (glibc maps it, and freeing it raises the threshold to
# 16 MB unless the threshold was fixed), then report the bytes in separate mappings while an 8 MB
# tensor lives and after it is freed.
PROBE = """
import ctypes, sys, torch
from omm_pem.allocator import map_large_blocks

class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                 "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = Info
if sys.argv[1] == "fixed":
    assert map_large_blocks(4)
torch.empty(2**22)  # 16 MB, freed at once
before = libc.mallinfo2().hblkhd
block = torch.empty(2**21)  # 8 MB
during = libc.mallinfo2().hblkhd - before
del block
print(during, libc.mallinfo2().hblkhd - before)
"""


def _mapped(mode: str) -> tuple[int, int]:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
    during, after = out.stdout.split()
    return int(during), int(after)


@glibc
def test_a_large_block_is_mapped_and_given_back() -> None:
    assert _mapped("default") == (0, 0)  # from the heap, where its pages stay once freed
    during, after = _mapped("fixed")
    assert during >= 8 * 2**20 and after == 0


@pytest.mark.parametrize("bad", [0, -1.0, MAX_MMAP_THRESHOLD_MB + 1, float("nan"), float("inf"), True, "4", None])
def test_bad_thresholds_are_refused(bad) -> None:
    with pytest.raises(ValueError, match=r"threshold_mb: expected a number in \(0, 32\] MB, got"):
        map_large_blocks(bad)


def test_the_kernels_huge_page_mode_is_the_bracketed_word(tmp_path) -> None:
    path = tmp_path / "enabled"
    path.write_text("always [madvise] never\n")
    assert hugepage_mode(path) == "madvise"
    path.write_text("[always] madvise never\n")
    assert hugepage_mode(path) == "always"
    path.write_text("garbled\n")
    assert hugepage_mode(path) is None
    assert hugepage_mode(tmp_path / "missing") is None


@pytest.mark.skipif(not glibc_malloc() or _glibc_version(_glibc()) < (2, 35), reason="needs glibc 2.35 or later")
def test_the_tunable_is_added_only_where_it_changes_something() -> None:
    assert hugepage_tunables({}, "madvise") == f"{HUGEPAGE_TUNABLE}=1"
    others = "glibc.malloc.arena_max=1"
    assert hugepage_tunables({"GLIBC_TUNABLES": others}, "madvise") == f"{others}:{HUGEPAGE_TUNABLE}=1"
    assert hugepage_tunables({"GLIBC_TUNABLES": f"{others}:{HUGEPAGE_TUNABLE}=0"}, "madvise") is None  # the user's
    assert hugepage_tunables({}, "always") is None and hugepage_tunables({}, "never") is None
    # replaced for a comparison of both, the other tunables kept; nothing where it is already so
    ours = {"GLIBC_TUNABLES": f"{HUGEPAGE_TUNABLE}=1:{others}"}
    assert hugepage_tunables(ours, "madvise", on=False, replace=True) == f"{others}:{HUGEPAGE_TUNABLE}=0"
    assert hugepage_tunables(ours, "madvise", on=True, replace=True) is None
    assert hugepage_tunables({}, "madvise", on=False, replace=True) == f"{HUGEPAGE_TUNABLE}=0"


def test_the_huge_page_setting_is_read_from_the_tunables() -> None:
    assert hugepage_setting({}) is None and hugepage_setting({"GLIBC_TUNABLES": "glibc.malloc.arena_max=1"}) is None
    assert hugepage_setting({"GLIBC_TUNABLES": f"glibc.malloc.arena_max=1:{HUGEPAGE_TUNABLE}=1"}) is True
    assert hugepage_setting({"GLIBC_TUNABLES": f"{HUGEPAGE_TUNABLE}=2"}) is True  # hugetlbfs pages: asked for too
    assert hugepage_setting({"GLIBC_TUNABLES": f"{HUGEPAGE_TUNABLE}=0"}) is False
    assert hugepage_setting({"GLIBC_TUNABLES": f"{HUGEPAGE_TUNABLE}=1:{HUGEPAGE_TUNABLE}=0"}) is False  # the last


# A process that starts itself again with the tunable, then maps a 32 MB block on its own: the
# kernel backs it with huge pages (AnonHugePages), and the second process does not start again.
RESTART = """
import os, sys, torch
from omm_pem.allocator import exec_with_hugepages, map_large_blocks
print("run", os.environ.get("GLIBC_TUNABLES", ""), flush=True)
exec_with_hugepages([sys.executable, *sys.orig_argv[1:]])
assert map_large_blocks(4)
block = torch.ones(2**23)
rollup = open("/proc/self/smaps_rollup").read()
print("huge", next(int(line.split()[1]) for line in rollup.splitlines() if line.startswith("AnonHugePages:")))
"""


@pytest.mark.skipif(hugepage_tunables({}) is None, reason="huge pages on request: needs glibc 2.35+ and THP 'madvise'")
def test_a_process_started_again_gets_huge_pages_once() -> None:
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    done = subprocess.run([sys.executable, "-c", RESTART], capture_output=True, text=True, check=True, env=env)
    runs = [line.split(" ", 1)[1] for line in done.stdout.splitlines() if line.startswith("run")]
    assert runs == ["", f"{HUGEPAGE_TUNABLE}=1"]  # started twice, the second time with the tunable
    assert done.stderr.count("starting again with GLIBC_TUNABLES=") == 1
    huge_kb = int(done.stdout.split("huge ")[1])
    assert huge_kb >= 2048  # at least one 2 MB page behind the block


def test_the_tcache_setting_is_read_from_the_tunables() -> None:
    assert tcache_setting({}) is None and tcache_setting({"GLIBC_TUNABLES": f"{HUGEPAGE_TUNABLE}=1"}) is None
    assert tcache_setting({"GLIBC_TUNABLES": f"{HUGEPAGE_TUNABLE}=1:{TCACHE_TUNABLE}=0"}) is False
    assert tcache_setting({"GLIBC_TUNABLES": f"{TCACHE_TUNABLE}=7"}) is True
    assert tcache_setting({"GLIBC_TUNABLES": f"{TCACHE_TUNABLE}=0:{TCACHE_TUNABLE}=3"}) is True  # the last


@pytest.mark.skipif(not glibc_malloc() or _glibc_version(_glibc()) < (2, 35), reason="needs glibc 2.35 or later")
def test_the_tunables_are_added_only_where_they_change_something() -> None:
    off = f"{TCACHE_TUNABLE}=0"
    assert malloc_tunables({}, "madvise") == f"{HUGEPAGE_TUNABLE}=1:{off}"
    assert malloc_tunables({}, "never") == off  # no huge pages to ask for; the cache is glibc's either way
    assert malloc_tunables({}, "madvise", hugepages=False) == off
    assert malloc_tunables({}, "madvise", tcache=True) == f"{HUGEPAGE_TUNABLE}=1"
    assert malloc_tunables({}, "never", tcache=True) is None
    # the user's settings stay, to any value, and the others are kept in front
    others = "glibc.malloc.arena_max=2"
    assert malloc_tunables({"GLIBC_TUNABLES": f"{others}:{TCACHE_TUNABLE}=7"}, "madvise") == (
        f"{others}:{TCACHE_TUNABLE}=7:{HUGEPAGE_TUNABLE}=1")
    assert malloc_tunables({"GLIBC_TUNABLES": f"{HUGEPAGE_TUNABLE}=0"}, "madvise") == f"{HUGEPAGE_TUNABLE}=0:{off}"
    assert malloc_tunables({"GLIBC_TUNABLES": f"{HUGEPAGE_TUNABLE}=1:{off}"}, "madvise") is None


# A process that starts itself again with the tunables, then frees 7 small chunks: with glibc's
# per-thread cache they stay in it, counted as in use by the heap; without it they return to the
# heap's free lists. It prints its GLIBC_TUNABLES and the bytes in use before and after the frees.
TCACHE_PROBE = """
import ctypes, os, sys
from omm_pem.allocator import exec_with_malloc_tunables

class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                 "fsmblks", "uordblks", "fordblks", "keepcost")]

print("run", os.environ.get("GLIBC_TUNABLES", ""), flush=True)
exec_with_malloc_tunables([sys.executable, *sys.orig_argv[1:]], hugepages=False, tcache=sys.argv[1] == "keep")
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype, libc.malloc.restype, libc.malloc.argtypes = Info, ctypes.c_void_p, (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
chunks = [libc.malloc(600) for _ in range(14)]  # every other one freed: no two free chunks touch
before = libc.mallinfo2().uordblks
for chunk in chunks[::2]:
    libc.free(chunk)
print("freed", before - libc.mallinfo2().uordblks)
"""


@pytest.mark.skipif(not glibc_malloc() or _glibc_version(_glibc()) < (2, 26), reason="needs glibc 2.26 or later")
@pytest.mark.parametrize("mode", ["off", "keep"])
def test_a_process_started_again_without_the_tcache_returns_small_chunks_to_the_heap(mode) -> None:
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    done = subprocess.run([sys.executable, "-c", TCACHE_PROBE, mode], capture_output=True, text=True, check=True,
                          env=env)
    runs = [line.split(" ", 1)[1] for line in done.stdout.splitlines() if line.startswith("run")]
    freed = int(done.stdout.split("freed ")[1])
    if mode == "off":
        assert runs == ["", f"{TCACHE_TUNABLE}=0"]  # started twice, the second time with the cache off
        assert freed >= 7 * 600  # the seven chunks are the heap's free space again
    else:
        assert runs == [""] and freed == 0  # not started again; the seven chunks sit in the cache
