"""The thread cap a query runs under: BLAS, and FAISS's OpenMP threads in the query's own thread."""

from __future__ import annotations

import threading

import faiss

from indexer.serving.blas import BlasLimit


def in_new_thread(work):
    out = []
    thread = threading.Thread(target=lambda: out.append(work()))
    thread.start()
    thread.join()
    return out[0]


def test_a_query_thread_runs_faiss_on_the_capped_openmp_threads_and_gets_its_own_back():
    limit = BlasLimit(1, openmp_threads=1)

    def capped():
        before = faiss.omp_get_max_threads()
        with limit.limit():
            inside = faiss.omp_get_max_threads()
        return before, inside, faiss.omp_get_max_threads()

    before, inside, after = in_new_thread(capped)
    assert inside == 1 and after == before
