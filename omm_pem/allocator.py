r"""Large CPU blocks mapped on their own: freed activations go back to the operating system.

PyTorch's CPU tensors come from the C library's ``malloc``. glibc serves a request below its *mmap
threshold* from its heap, where freed memory stays resident for later requests, and a request at
or above it from a mapping of its own, returned to the system by ``free``. The threshold starts at
128 kB but rises to the size of every mapped block that is freed (up to 32 MB on 64-bit Linux), so
after the first training step nearly every activation of a batch-128 step lives in the heap.
There the blocks of one step leave holes that the next step's blocks do not fit, and the resident
memory of the process ends hundreds of MB above what its tensors hold at any moment.

:func:`map_large_blocks` fixes the threshold (``mallopt(M_MMAP_THRESHOLD, bytes)``, which also
stops glibc from raising it): each block of at least ``threshold_mb`` gets its own mapping, and
its pages leave the process when it is freed. The price is time: the kernel hands out zeroed pages
for every new mapping. Measured with ``omm-pem bench`` (``low_memory_variant``) and in the FAQ.

The setting holds for the whole process, from the call on; the memory already in the heap stays
there. It is what ``train.malloc_mmap_threshold_mb`` applies at the start of training. With
another C library (macOS, musl) nothing is changed and the function returns False.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import math
import sys

__all__ = ["map_large_blocks", "glibc_malloc", "valid_threshold_mb", "MAX_MMAP_THRESHOLD_MB"]

#: glibc's largest mmap threshold on 64-bit systems (``DEFAULT_MMAP_THRESHOLD_MAX``, 32 MiB).
MAX_MMAP_THRESHOLD_MB = 32.0

_M_MMAP_THRESHOLD = -3  # mallopt's parameter number, from glibc's <malloc.h>


def map_large_blocks(threshold_mb: float) -> bool:
    """Let glibc's malloc map every block of at least ``threshold_mb`` MB (2**20 bytes) on its own.

    Args:
        threshold_mb (float): in (0, :data:`MAX_MMAP_THRESHOLD_MB`]; 4 keeps batch-128 training of
            the default model with both memory switches under 1 GB on a 2-core CPU (see the FAQ).

    Returns:
        bool: True when glibc took the setting; False where the C library is not glibc (nothing
        changed).

    Raises:
        ValueError: ``threshold_mb`` is not a number in (0, 32].
    """
    if not valid_threshold_mb(threshold_mb):
        raise ValueError(f"threshold_mb: expected a number in (0, {MAX_MMAP_THRESHOLD_MB:g}] MB, got {threshold_mb!r}")
    libc = _glibc()
    if libc is None:
        return False
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, int(threshold_mb * 2**20)))


def valid_threshold_mb(value) -> bool:
    """Whether ``value`` is a threshold :func:`map_large_blocks` takes: a number in (0, 32] MB."""
    return (not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
            and 0 < value <= MAX_MMAP_THRESHOLD_MB)


def glibc_malloc() -> bool:
    """True when this process's malloc is glibc's, where :func:`map_large_blocks` takes effect."""
    return _glibc() is not None


@functools.cache
def _glibc() -> ctypes.CDLL | None:
    """This process's C library where it is glibc (with ``mallopt``), else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    if not (hasattr(libc, "gnu_get_libc_version") and hasattr(libc, "mallopt")):  # glibc's own
        return None
    libc.mallopt.argtypes, libc.mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return libc
