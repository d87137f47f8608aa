"""Bulk job leases on a real SQLite file and a real PostgreSQL database (`-k postgres`): processes
claiming at once each get other jobs, a live lease is never taken, a lease left to run out is taken
over and its old holder can then neither renew nor give it back, and an ended job's lease is taken
only for its callback. Each "process" is a `Store` of its own (its own engine and connections)."""

from __future__ import annotations

import threading
from datetime import timedelta

from sqlalchemy import update

from indexer.serving.enrollment_jobs import (
    ENDED,
    cancel_job,
    claim_job,
    claim_next_job,
    holds_lease,
    release_lease,
    renew_lease,
)
from indexer.store.database import Store
from indexer.store.schema import EnrollmentJob, utcnow


def _queued_jobs(store: Store, count: int) -> list[int]:
    with store.session() as session:
        jobs = [EnrollmentJob(status="queued") for _ in range(count)]
        session.add_all(jobs)
        session.flush()
        return [job.id for job in jobs]


def test_processes_claiming_at_once_each_take_other_jobs(database_url, tmp_path):
    stores = [Store(database_url, tmp_path, upgrade=i == 0) for i in range(4)]
    try:
        job_ids = _queued_jobs(stores[0], 6)
        taken: dict[str, list[int]] = {f"p{i}": [] for i in range(len(stores))}
        start = threading.Barrier(len(stores))

        def claim_all(owner: str, store: Store) -> None:
            start.wait()
            while True:
                with store.session() as session:
                    claimed = claim_next_job(session, owner, lease_s=60)
                if claimed is None:
                    return
                taken[owner].append(claimed[0])

        threads = [threading.Thread(target=claim_all, args=(f"p{i}", s)) for i, s in enumerate(stores)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
        every = sorted(j for jobs in taken.values() for j in jobs)
        assert every == sorted(job_ids)  # each job to exactly one process
        with stores[1].sessionmaker() as session:
            for owner, jobs in taken.items():
                assert all(holds_lease(session, j, owner) for j in jobs)
                assert all(session.get(EnrollmentJob, j).status == "running" for j in jobs)
    finally:
        for store in stores:
            store.dispose()


def test_a_lease_run_out_is_taken_over_and_lost_to_its_old_holder(database_url, tmp_path):
    store = Store(database_url, tmp_path)
    try:
        (job_id,) = _queued_jobs(store, 1)
        with store.session() as session:
            assert claim_job(session, job_id, "dead", lease_s=60) == ""
        with store.session() as session:
            assert claim_next_job(session, "alive", lease_s=60) is None  # held, not run out
            assert renew_lease(session, job_id, "dead", lease_s=60)
        with store.session() as session:  # the holder stops beating: its lease runs out
            session.execute(update(EnrollmentJob).where(EnrollmentJob.id == job_id)
                            .values(lease_until=utcnow() - timedelta(seconds=1)))
        with store.session() as session:
            assert claim_next_job(session, "alive", lease_s=60) == (job_id, "dead")
        with store.session() as session:
            assert not renew_lease(session, job_id, "dead", lease_s=60)
            release_lease(session, job_id, "dead")  # a no-op: no longer its lease
        with store.sessionmaker() as session:
            assert holds_lease(session, job_id, "alive")
    finally:
        store.dispose()


def test_an_ended_jobs_lease_is_taken_only_for_its_callback(database_url, tmp_path):
    store = Store(database_url, tmp_path)
    try:
        (job_id,) = _queued_jobs(store, 1)
        with store.session() as session:
            assert claim_next_job(session, "worker", lease_s=60) == (job_id, "")
            assert cancel_job(session, job_id)  # cancelled while the worker holds it
        with store.session() as session:
            assert claim_next_job(session, "other", lease_s=60) is None
            assert claim_job(session, job_id, "sender", lease_s=60, statuses=ENDED) is None  # worker still on it
            release_lease(session, job_id, "worker")
        with store.session() as session:
            assert claim_job(session, job_id, "sender", lease_s=60, statuses=ENDED) == ""
            assert session.get(EnrollmentJob, job_id).status == "cancelled"
    finally:
        store.dispose()
