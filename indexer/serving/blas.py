"""`BlasLimit`: the one BLAS-thread cap, held while a query runs and while `barkid eval` scores its
pairs (docs/decisions/blas-threads.md), with FAISS's OpenMP threads beside it."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

from threadpoolctl import ThreadpoolController


class BlasLimit:
    """Caps BLAS threads at `threads` inside `limit()` (threadpoolctl); None leaves BLAS as
    configured (OPENBLAS_NUM_THREADS). One thread by default: GV's many medium GEMMs run slower
    when OpenBLAS threads spin against each other on a shared CPU (blas-threads.md).

    `openmp_threads` caps OpenMP (FAISS's searches) inside `limit()` as well, None leaves it: an
    OpenMP thread count is per thread, and a thread that never set one — a request's worker thread
    — runs FAISS on every core whatever the thread that opened the service set (the OpenBLAS
    bundled here happens to set OpenMP's count with its own; this does not depend on it)."""

    def __init__(self, threads: int | None = 1, openmp_threads: int | None = None) -> None:
        self.threads = threads
        self.openmp_threads = openmp_threads
        self._controller: ThreadpoolController | None = None

    def limit(self) -> AbstractContextManager[object]:
        limits = {api: int(n) for api, n in (("blas", self.threads), ("openmp", self.openmp_threads)) if n is not None}
        if not limits:
            return nullcontext()
        if self._controller is None:
            self._controller = ThreadpoolController()
        return self._controller.limit(limits=limits)
