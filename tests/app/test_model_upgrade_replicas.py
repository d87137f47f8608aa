"""A model upgrade on two `barkid serve` processes (real uvicorns) sharing one real PostgreSQL
database and one data dir: asked of both at once it runs once, a rollback asked of the other
process while it runs is refused, and when the process running it is SIGKILLed the other takes
it over once the lease has run out and switches. A tiny gallery keeps the recompute short."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from tests.app.conftest import (
    ENROLLED,
    NEVER_ENROLLED,
    VOCABULARY_K,
    Server,
    assert_problem,
    database_env,
    photos_of,
    query_rows,
    split,
)
from tests.support.model_upgrade import calibration_folders, enroll_forest, store_vocabulary
from tests.support.server import wait_until, wait_while_progressing

pytestmark = pytest.mark.parametrize("database_engine", ["postgres"], indirect=True, scope="module")

LEASE_S = 3  # short, so the takeover comes soon after the kill
PHOTOS_PER_SURFACE = 3
NEW_MODEL = "rootsift"


@pytest.fixture(scope="module")
def two(prepared, service_database_url, synth_crops: Path):
    """Two processes on one database, a forest of three surfaces enrolled through the first, a
    vocabulary of the new model stored, and calibration folders in the shared data dir."""
    store_vocabulary(service_database_url, prepared.data_dir, NEW_MODEL, [synth_crops / s for s in NEVER_ENROLLED],
                     VOCABULARY_K)
    calibration_folders(prepared.data_dir, [p for s in ENROLLED for p in split(synth_crops, s)[1]],
                        [p for s in NEVER_ENROLLED for p in photos_of(synth_crops, s)[:3]])
    env = {**database_env(service_database_url), "BARKID_JOB_LEASE_SECONDS": str(LEASE_S)}
    servers = [Server(prepared.data_dir, extra_env=env) for _ in range(2)]
    with ThreadPoolExecutor(2) as pool:
        list(pool.map(lambda s: s.start(timeout=150), servers))
    enroll_forest(servers[0], prepared.keys.enroll, {label: split(synth_crops, label)[0][:PHOTOS_PER_SURFACE]
                                                      for label in ENROLLED})
    yield servers
    for server in servers:
        server.stop()


def stored_record(database: str) -> dict:
    (text,) = query_rows(database, "SELECT value FROM settings WHERE key = 'model_upgrade'")[0]
    return json.loads(text)


def test_an_upgrade_asked_of_two_processes_runs_once_refuses_a_rollback_and_survives_its_process(two, keys):
    database = two[0].database
    body = {"descriptor": NEW_MODEL, "positives": ["calibration/positives"], "negatives": ["calibration/negatives"]}

    def ask(server: Server):
        with server.client(keys.admin) as client:
            return client.post("/v1/admin/reindex", json=body)

    with ThreadPoolExecutor(2) as pool:
        answers = list(pool.map(ask, two))
    assert sorted(a.status_code for a in answers) == [202, 409], [a.text for a in answers]
    refused = next(a for a in answers if a.status_code == 409)
    assert_problem(refused, 409, type="model-upgrade-conflict")
    runner = two[[a.status_code for a in answers].index(202)]
    other = next(s for s in two if s is not runner)
    record = stored_record(database)
    assert len(record["claims"]) == 1 and int(record["claims"][0].split(":")[1]) == runner.process.pid

    with other.client(keys.admin) as client:  # the other process, while the first one runs it
        assert_problem(client.post("/v1/admin/reindex/rollback"), 409, "held by", type="model-upgrade-conflict")

    at_kill = wait_until(lambda: (lambda r: r if r["status"] == "calibrating" or (r.get("done") or 0) >= 1 else None)(
        stored_record(database)), 120, "the upgrade did not get under way")
    runner.kill()
    assert at_kill["status"] in ("reindexing", "calibrating"), "the upgrade ended before the kill; nothing was tested"

    def switched():
        with other.client(keys.admin) as client:
            record = client.get("/v1/admin/reindex").json()
        assert record["status"] != "failed", record
        return record if record["status"] == "switched" else None

    def progress():  # the takeover's state: any change in it means the other process is working
        record = stored_record(database)
        return record["status"], record.get("done"), record.get("taken_over"), record.get("lease_owner")

    wait_while_progressing(switched, progress, 180, 900, "the other process did not finish the upgrade")
    record = stored_record(database)
    assert [int(c.split(":")[1]) for c in record["claims"]] == [runner.process.pid, other.process.pid]
    assert record["taken_over"] == 1 and record["lease_owner"] is None  # taken over once, its lease given back
    assert record["counts"]["recomputed"] + record["counts"]["current"] == len(ENROLLED) * PHOTOS_PER_SURFACE
    with other.client(keys.enroll) as client:
        ready = client.get("/readyz").json()
        assert ready["status"]["descriptor"] == NEW_MODEL and ready["status"]["threshold_source"] == "calibrated"
