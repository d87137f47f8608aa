"""The C heap of `barkid serve`: few malloc arenas, large blocks mapped on their own, and freed
memory handed back after each photo.

A photo's decode and SIFT pyramid take a few hundred MB for a moment, in blocks of 1–120 MB.
glibc raises its mmap threshold to the size of the largest block freed (up to 32 MB), so after
the first photo such blocks come from the arenas, where what is freed stays resident and is cut
into pieces that the next photo's differently sized blocks do not fit: the resident set grew
from one photo to the next (`benchmarks/photo_memory.py`, docs/decisions/working-pixels.md).
A fixed threshold (`MMAP_THRESHOLD`: every block of 1 MiB or more is a mapping of its own,
unmapped when freed), two arenas, and `malloc_trim` once a signature slot is given back keep it
at its base. Elsewhere than glibc all three are no-ops.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_MMAP_THRESHOLD = -3  # mallopt parameters (glibc malloc.h)
M_ARENA_MAX = -8
ARENAS = 2
MMAP_THRESHOLD = 1 << 20  # bytes: a 1600 × 1200 grey frame (1.9 MB) and everything larger is mapped

_libc = None


def _glibc():
    global _libc
    if _libc is None:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _libc = libc if hasattr(libc, "malloc_trim") and hasattr(libc, "mallopt") else False
        except OSError:
            _libc = False
    return _libc or None


def limit_arenas() -> None:
    """At most `ARENAS` malloc arenas for the process, and blocks of `MMAP_THRESHOLD` bytes or more
    mapped on their own (call before the worker threads start)."""
    if (libc := _glibc()) is not None:
        libc.mallopt(M_ARENA_MAX, ARENAS)
        libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)


def give_back() -> None:
    """Return the heap's free memory to the system (after a photo's signature is done)."""
    if (libc := _glibc()) is not None:
        libc.malloc_trim(0)
