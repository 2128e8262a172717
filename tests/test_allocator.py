"""map_large_blocks: with the threshold fixed, a large block gets its own mapping and leaves the
process when freed; without it, glibc's risen threshold puts the same block in its heap."""

from __future__ import annotations

import subprocess
import sys

import pytest

from omm_pem.allocator import MAX_MMAP_THRESHOLD_MB, glibc_malloc, map_large_blocks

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
