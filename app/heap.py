"""The C heap of `barkid serve`: few malloc arenas, and freed memory handed back after each photo.

A photo's decode and SIFT pyramid take a few hundred MB for a moment; glibc keeps what is freed in
the arena of the thread that freed it, one arena per worker thread, so the resident set grew with
every large photo instead of returning to its base (`benchmarks/photo_memory.py`,
docs/decisions/working-pixels.md). Two arenas, and `malloc_trim` once a signature slot is given
back, keep it near the base. Elsewhere than glibc both are no-ops.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_ARENA_MAX = -8  # mallopt parameter (glibc malloc.h)
ARENAS = 2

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
    """At most `ARENAS` malloc arenas for the process (call before the worker threads start)."""
    if (libc := _glibc()) is not None:
        libc.mallopt(M_ARENA_MAX, ARENAS)


def give_back() -> None:
    """Return the heap's free memory to the system (after a photo's signature is done)."""
    if (libc := _glibc()) is not None:
        libc.malloc_trim(0)
