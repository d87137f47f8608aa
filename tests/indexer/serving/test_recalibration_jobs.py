"""Recalibration rows on a real SQLite file and a real PostgreSQL database (`-k postgres`): one
active at a time however many processes ask at once, one process holds its lease, a lease left
to run out is taken over and its old holder can then neither renew nor finish it. Each
"process" is a `Store` of its own (its own engine and connections)."""

from __future__ import annotations

import threading
from datetime import timedelta

import pytest
from sqlalchemy import update

from indexer.serving.recalibration_jobs import (
    RecalibrationRunning,
    claim_recalibration,
    finish_recalibration,
    last_finished,
    latest_recalibration,
    release_recalibration,
    renew_recalibration,
    request_recalibration,
)
from indexer.store.database import Store
from indexer.store.schema import RecalibrationRecord, utcnow


def _stores(database_url, tmp_path, count):
    return [Store(database_url, tmp_path, upgrade=i == 0) for i in range(count)]


def test_processes_asking_at_once_queue_one_recalibration(database_url, tmp_path):
    stores = _stores(database_url, tmp_path, 4)
    try:
        outcomes: list[str] = []
        start = threading.Barrier(len(stores))

        def ask(store: Store, name: str) -> None:
            start.wait()
            try:
                request_recalibration(store, name, 50)
                outcomes.append("queued")
            except RecalibrationRunning:
                outcomes.append("refused")

        threads = [threading.Thread(target=ask, args=(s, f"p{i}")) for i, s in enumerate(stores)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
        assert sorted(outcomes) == ["queued", "refused", "refused", "refused"]
        latest = latest_recalibration(stores[0])
        assert latest["status"] == "queued" and latest["sample"] == 50 and latest["done"] == 0
    finally:
        for store in stores:
            store.dispose()


def test_one_process_holds_the_lease_and_a_finished_one_frees_the_next_request(database_url, tmp_path):
    first, second = _stores(database_url, tmp_path, 2)
    try:
        queued = request_recalibration(first, "admin key 1", 20)
        claimed = [claim_recalibration(s, f"p{i}", lease_s=60) for i, s in enumerate((first, second))]
        assert claimed.count(None) == 1 and (queued["id"], 20) in claimed
        owner = "p0" if claimed[0] else "p1"
        other = "p1" if owner == "p0" else "p0"
        assert latest_recalibration(first)["status"] == "running"
        assert renew_recalibration(first, queued["id"], owner, 60, done=7)
        assert not renew_recalibration(first, queued["id"], other, 60)
        assert latest_recalibration(second)["done"] == 7
        with pytest.raises(RecalibrationRunning):
            request_recalibration(second, "enrollment job 3", 20)
        assert not finish_recalibration(second, queued["id"], other, result={"threshold": 1.0, "sample": 20})
        assert finish_recalibration(second, queued["id"], owner, result={"threshold": 41.0, "sample": 20})
        ended = latest_recalibration(first)
        assert ended["status"] == "done" and ended["result"]["threshold"] == 41.0 and ended["finished"]
        assert last_finished(first)["id"] == queued["id"]
        again = request_recalibration(second, "enrollment job 3", 20)  # nothing active any more
        assert again["id"] > queued["id"] and again["trigger"] == "enrollment job 3"
    finally:
        first.dispose()
        second.dispose()


def test_a_lease_left_to_run_out_is_taken_over_and_the_old_holder_is_shut_out(database_url, tmp_path):
    first, second = _stores(database_url, tmp_path, 2)
    try:
        queued = request_recalibration(first, "admin key 1", 20)
        assert claim_recalibration(first, "dead", lease_s=60) == (queued["id"], 20)
        assert claim_recalibration(second, "alive", lease_s=60) is None  # a live lease is never taken
        with first.session() as session:  # the dead process's lease runs out
            session.execute(update(RecalibrationRecord).values(lease_until=utcnow() - timedelta(seconds=1)))
        assert claim_recalibration(second, "alive", lease_s=60) == (queued["id"], 20)
        assert not renew_recalibration(first, queued["id"], "dead", 60)
        assert not finish_recalibration(first, queued["id"], "dead", error="late")
        release_recalibration(second, queued["id"], "alive")  # stopping: queued again for anyone
        assert latest_recalibration(first)["status"] == "queued"
        assert claim_recalibration(first, "restarted", lease_s=60) == (queued["id"], 20)
        assert finish_recalibration(first, queued["id"], "restarted", error="ValueError: no photos")
        failed = latest_recalibration(second)
        assert failed["status"] == "failed" and failed["error"] == "ValueError: no photos"
        assert last_finished(second) is None
    finally:
        first.dispose()
        second.dispose()
