"""`BlasLimit`: BLAS threads capped while a query runs."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

from threadpoolctl import ThreadpoolController


class BlasLimit:
    """Caps BLAS threads at `threads` inside `limit()` (threadpoolctl); None leaves BLAS as
    configured (OPENBLAS_NUM_THREADS).

    GV's GEMMs are many medium ones; on a shared 2-core machine, two OpenBLAS threads made them
    2.7× slower than one (200 candidates: 418 ms vs 152 ms wall; docs/decisions/blas-threads.md)."""

    def __init__(self, threads: int | None = 1) -> None:
        self.threads = threads
        self._controller: ThreadpoolController | None = None

    def limit(self) -> AbstractContextManager[object]:
        if self.threads is None:
            return nullcontext()
        if self._controller is None:
            self._controller = ThreadpoolController()
        return self._controller.limit(limits=int(self.threads), user_api="blas")
