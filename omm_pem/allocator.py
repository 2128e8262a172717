r"""Large CPU blocks mapped on their own: freed activations go back to the operating system.

PyTorch's CPU tensors come from the C library's ``malloc``. glibc serves a request from a free
chunk of its heap where one is large enough; freed memory stays there, resident, for later
requests. Otherwise it grows the heap, or, for a request at or above its *mmap threshold*, maps the
block on its own, and ``free`` returns such a mapping to the system. The threshold starts at
128 kB but rises to the size of every mapped block that is freed (up to 32 MB on 64-bit Linux), so
after the first training step nearly every activation of a batch-128 step lives in the heap.
There the blocks of one step leave holes that the next step's blocks do not fit, and the resident
memory of the process ends hundreds of MB above what its tensors hold at any moment.

:func:`map_large_blocks` fixes the threshold (``mallopt(M_MMAP_THRESHOLD, bytes)``, which also
stops glibc from raising it): a block of at least ``threshold_mb`` that no free chunk of the heap
holds gets its own mapping, and its pages leave the process when it is freed; as such blocks never
return to the heap, few free chunks there are that large. The price is time: the kernel hands out
zeroed pages for every new mapping. Measured with ``omm-pem bench`` (``low_memory_variant``) and in the FAQ.

The setting holds for the whole process, from the call on; the memory already in the heap stays
there. It is what ``train.malloc_mmap_threshold_mb`` applies at the start of training. With
another C library (macOS, musl) nothing is changed and the function returns False.

**Huge pages.** Most of that price is page faults: the kernel maps a fresh block 4 kB at a time.
With transparent huge pages (THP) it maps 2 MB at a time. Where the kernel gives them only to
memory that asks (``/sys/kernel/mm/transparent_hugepage/enabled`` reads ``madvise``, the common
default), glibc 2.35 and later asks for them when started with the tunable
``GLIBC_TUNABLES=glibc.malloc.hugetlb=1``. A tunable is read once, when the process starts, so
:func:`exec_with_hugepages` starts the process again with it: ``omm-pem train``, ``omm-pem run``
and ``omm-pem bench`` do so unless ``train.malloc_hugepages`` is false. It helps without the
threshold too: glibc gives part of its heap back to the system between training steps, and the
next step faults it in again (the defaults ran 0.99 to 1.14 times as fast with it in four runs of
the benchmark's fresh processes, at resident peaks 2 to 56 MB higher). Where THP is ``always``
every mapping gets them already; where it is ``never``, or where ``GLIBC_TUNABLES`` already sets
``glibc.malloc.hugetlb`` (set it to 0 to opt out), nothing changes.

**The per-thread cache.** glibc 2.26 and later keep up to seven freed chunks of each small size
(up to 1032 bytes) per thread, in its *tcache*, for the next request of that size. A chunk there
counts as in use for the heap: it is never merged with its free neighbours. A training step makes
and frees thousands of small blocks (tensors' C++ objects, autograd's nodes) between its large
ones, and the cached chunks stay where the large blocks were, so a freed stretch of the heap
comes back cut into runs too short for the next step's large blocks, and the heap grows. With the
cache off (``GLIBC_TUNABLES=glibc.malloc.tcache_count=0``) a freed small chunk merges with its
neighbours again. At the defaults (batch 128, huge pages), that took the resident peak from 1122
to 1134 MB down to 1006 to 1010 MB at the same speed, and, with a 12 MB threshold too, to 887 to
903 MB, for the threshold's page faults (:func:`malloc_tunables`; ``train.malloc_tcache``; the
benchmark's ``tcache_variant``).
A tunable, it too is set when the process starts: :func:`exec_with_malloc_tunables` sets both.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import math
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

__all__ = ["map_large_blocks", "glibc_malloc", "valid_threshold_mb", "MAX_MMAP_THRESHOLD_MB", "hugepage_mode",
           "hugepages_on_request", "hugepage_setting", "hugepage_tunables", "exec_with_hugepages",
           "HUGEPAGE_TUNABLE", "TCACHE_TUNABLE", "tcache_setting", "malloc_tunables", "exec_with_malloc_tunables"]

#: glibc's largest mmap threshold on 64-bit systems (``DEFAULT_MMAP_THRESHOLD_MAX``, 32 MiB).
MAX_MMAP_THRESHOLD_MB = 32.0

_M_MMAP_THRESHOLD = -3  # mallopt's parameter number, from glibc's <malloc.h>

#: glibc's tunable (2.35 and later) that makes malloc ask for transparent huge pages
#: (``madvise(MADV_HUGEPAGE)``) for its heap and its separately mapped blocks.
HUGEPAGE_TUNABLE = "glibc.malloc.hugetlb"

#: glibc's tunable (2.26 and later) for the number of freed chunks of each small size its per-thread
#: cache keeps; 0 switches the cache off.
TCACHE_TUNABLE = "glibc.malloc.tcache_count"

_THP_ENABLED = Path("/sys/kernel/mm/transparent_hugepage/enabled")


def map_large_blocks(threshold_mb: float) -> bool:
    """Let glibc's malloc map every block of at least ``threshold_mb`` MB (2**20 bytes) on its own.

    Args:
        threshold_mb (float): in (0, :data:`MAX_MMAP_THRESHOLD_MB`]; 12, with huge pages and
            glibc's per-thread cache off (``omm-pem train``'s defaults), brings batch-128 training
            of the default model to about 900 MB on a 2-core CPU, at about 0.8 times its speed
            (about 1 GB with the cache on), and 4 with both memory switches lower still (see the
            FAQ).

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


def hugepage_mode(path: Path = _THP_ENABLED) -> str | None:
    """The kernel's transparent-huge-page mode: ``"always"``, ``"madvise"`` or ``"never"`` (the
    bracketed word of ``path``), or None where it cannot be read (not Linux, no THP)."""
    try:
        text = path.read_text()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1 : end] if 0 <= start < end else None


def hugepages_on_request(mode: str | None = None) -> bool:
    """Whether glibc's tunable decides if malloc gets transparent huge pages, so that
    :func:`exec_with_hugepages` (``train.malloc_hugepages``) changes anything on this machine.

    Args:
        mode (str | None): the kernel's THP mode; None (default) reads it (:func:`hugepage_mode`).

    Returns:
        bool: True where the C library is glibc 2.35 or later and the mode is ``"madvise"``;
        False otherwise (``"always"`` gives huge pages without asking, ``"never"`` not at all).
    """
    libc = _glibc()
    mode = hugepage_mode() if mode is None else mode
    return libc is not None and mode == "madvise" and _glibc_version(libc) >= (2, 35)


def hugepage_setting(environ: Mapping[str, str] | None = None) -> bool | None:
    """What a process's ``GLIBC_TUNABLES`` sets ``glibc.malloc.hugetlb`` to, the last value
    winning, as glibc reads it.

    Args:
        environ (Mapping | None): the environment; None (default) ``os.environ``.

    Returns:
        bool | None: True for a value other than 0 (huge pages asked for), False for 0, None where
        the tunable is not set.

    Example:
        >>> hugepage_setting({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1:glibc.malloc.hugetlb=0"})
        False
    """
    return _nonzero_setting(HUGEPAGE_TUNABLE, environ)


def _nonzero_setting(tunable: str, environ: Mapping[str, str] | None) -> bool | None:
    """Whether ``environ``'s ``GLIBC_TUNABLES`` sets ``tunable`` to a value other than 0 (its last
    value, as glibc reads it); None where it is not set."""
    values = [value for name, value in _tunables(environ) if name == tunable and value is not None]
    return None if not values else values[-1].strip() != "0"


def _tunables(environ: Mapping[str, str] | None) -> list[tuple[str, str | None]]:
    """``environ``'s (default ``os.environ``) ``GLIBC_TUNABLES`` as (name, value) pairs in order
    (value None for a name without ``=``)."""
    text = (os.environ if environ is None else environ).get("GLIBC_TUNABLES", "")
    return [(item.partition("=")[0], item.partition("=")[2] if "=" in item else None)
            for item in text.split(":") if item]


def hugepage_tunables(environ: Mapping[str, str] | None = None, mode: str | None = None,
                      on: bool = True, replace: bool = False) -> str | None:
    """The ``GLIBC_TUNABLES`` value that adds ``glibc.malloc.hugetlb=1`` to ``environ``'s, where that
    would give this process's malloc transparent huge pages it does not have; else None. With
    ``on=False``, where it would, the value that adds ``glibc.malloc.hugetlb=0`` instead (the same
    process without them, for a comparison).

    None where the tunable decides nothing (:func:`hugepages_on_request` with ``mode``), or where
    ``environ`` (default ``os.environ``) already sets the tunable, to any value: the user's choice
    stands. With ``replace``, such a setting is replaced by ``on``'s instead (None where it already
    is ``on``'s): for a measurement that compares both.
    """
    if not hugepages_on_request(mode):
        return None
    setting = hugepage_setting(environ)
    if setting is not None and (not replace or setting == on):
        return None
    others = [name if value is None else f"{name}={value}" for name, value in _tunables(environ)
              if name != HUGEPAGE_TUNABLE]
    return ":".join([*others, f"{HUGEPAGE_TUNABLE}={int(on)}"])


def exec_with_hugepages(argv: Sequence[str]) -> None:
    """:func:`exec_with_malloc_tunables` with huge pages alone: glibc's per-thread cache as it is."""
    exec_with_malloc_tunables(argv, hugepages=True, tcache=True)


def tcache_setting(environ: Mapping[str, str] | None = None) -> bool | None:
    """Whether a process's ``GLIBC_TUNABLES`` leaves glibc's per-thread cache on (True: a count
    other than 0) or switches it off (False: ``glibc.malloc.tcache_count=0``), the last value
    winning; None where the tunable is not set.

    Example:
        >>> tcache_setting({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1:glibc.malloc.tcache_count=0"})
        False
    """
    return _nonzero_setting(TCACHE_TUNABLE, environ)


def malloc_tunables(environ: Mapping[str, str] | None = None, mode: str | None = None, hugepages: bool = True,
                    tcache: bool = False) -> str | None:
    """The ``GLIBC_TUNABLES`` value that adds to ``environ``'s (default ``os.environ``) what
    ``omm-pem train`` asks of malloc, where that changes anything; else None.

    Args:
        environ (Mapping | None): the environment; None (default) ``os.environ``.
        mode (str | None): the kernel's THP mode; None (default) reads it.
        hugepages (bool): add ``glibc.malloc.hugetlb=1`` where it gives huge pages
            (:func:`hugepage_tunables`). Default True.
        tcache (bool): False (default) adds ``glibc.malloc.tcache_count=0``, glibc's per-thread
            cache of small freed chunks off, on glibc 2.26 and later; True leaves the cache alone.

    Returns:
        str | None: the value, the tunables of ``environ`` first; None where nothing is added. A
        tunable that ``environ`` sets already, to any value, is the user's choice and stays.

    Example:
        >>> malloc_tunables({}, "never") == ("glibc.malloc.tcache_count=0" if glibc_malloc() else None)
        True
    """
    value = hugepage_tunables(environ, mode) if hugepages else None
    libc = _glibc()
    if not tcache and libc is not None and _glibc_version(libc) >= (2, 26) and tcache_setting(environ) is None:
        base = value if value is not None else (os.environ if environ is None else environ).get("GLIBC_TUNABLES", "")
        value = ":".join([item for item in base.split(":") if item] + [f"{TCACHE_TUNABLE}=0"])
    return value


def exec_with_malloc_tunables(argv: Sequence[str], hugepages: bool = True, tcache: bool = False) -> None:
    """Start this process again as ``argv`` (``argv[0]``: the executable's path) with
    :func:`malloc_tunables` in its environment, where they change anything; otherwise return at
    once. It says so in one line on stderr. The new process keeps the process id and the rest of
    the environment, and finds the tunables set, so it does not start again.

    Args:
        hugepages (bool): ask for malloc's transparent huge pages. Default True.
        tcache (bool): keep glibc's per-thread cache of small freed chunks; False (default)
            switches it off.

    Raises:
        OSError: the new process could not start (``os.execve``'s error).
    """
    value = malloc_tunables(hugepages=hugepages, tcache=tcache)
    if value is None:
        return
    added = {name for name, _ in _tunables({"GLIBC_TUNABLES": value})} - {name for name, _ in _tunables(None)}
    what = [text for name, text in ((HUGEPAGE_TUNABLE, "malloc's transparent huge pages"),
                                    (TCACHE_TUNABLE, "its per-thread cache off")) if name in added]
    print(f"starting again with GLIBC_TUNABLES={value} ({' and '.join(what)})", file=sys.stderr)
    for stream in (sys.stdout, sys.stderr):  # exec drops what Python has not written yet
        stream.flush()
    os.execve(argv[0], list(argv), {**os.environ, "GLIBC_TUNABLES": value})


def _glibc_version(libc: ctypes.CDLL) -> tuple[int, ...]:
    """glibc's version, e.g. (2, 36); (0,) where it cannot be read."""
    try:
        libc.gnu_get_libc_version.restype = ctypes.c_char_p
        return tuple(int(part) for part in libc.gnu_get_libc_version().decode().split(".")[:2])
    except (AttributeError, ValueError):
        return (0,)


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
