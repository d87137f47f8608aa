"""`BlasLimit`: the one BLAS-thread cap, held while a query runs and while `barkid eval` scores its
pairs (docs/decisions/blas-threads.md)."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

from threadpoolctl import ThreadpoolController


class BlasLimit:
    """Caps BLAS threads at `threads` inside `limit()` (threadpoolctl); None leaves BLAS as
    configured (OPENBLAS_NUM_THREADS). One thread by default: GV's many medium GEMMs run slower
    when OpenBLAS threads spin against each other on a shared CPU (blas-threads.md)."""

    def __init__(self, threads: int | None = 1) -> None:
        self.threads = threads
        self._controller: ThreadpoolController | None = None

    def limit(self) -> AbstractContextManager[object]:
        if self.threads is None:
            return nullcontext()
        if self._controller is None:
            self._controller = ThreadpoolController()
        return self._controller.limit(limits=int(self.threads), user_api="blas")
