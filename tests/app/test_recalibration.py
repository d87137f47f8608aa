"""The threshold recalibrated from the gallery on a live service (real `barkid serve`, real SQLite
file or PostgreSQL database, FAISS, the served ONNX model, photos rendered by `indexer.synth`):
asked for by an admin key or queued by a bulk job that leaves the calibration stale, one at a
time (409 while one is active), its record served by identify and shown by GET and /readyz."""

from __future__ import annotations

import time

import pytest

from indexer.pipeline.calibrate import VALIDATION_SOURCE
from indexer.serving.thresholds import save_threshold
from indexer.store.database import Store
from tests.app.conftest import (
    DATABASE_ENGINES,
    ENROLLED,
    NEVER_ENROLLED,
    Server,
    assert_problem,
    database_env,
    photos_of,
    split,
)
from tests.support.model_upgrade import enroll_forest

pytestmark = pytest.mark.parametrize("database_engine", DATABASE_ENGINES, indirect=True, scope="module")

ENROLLED_PHOTOS = 4  # per surface
SAMPLE = 10  # the smallest sample the setting allows: every tree of this gallery once


@pytest.fixture(scope="module")
def server(prepared, service_database_url, synth_crops):
    server = Server(prepared.data_dir, extra_env={**database_env(service_database_url),
                                                  "BARKID_RECALIBRATION_SAMPLE": str(SAMPLE)}).start()
    enroll_forest(server, prepared.keys.enroll, {label: split(synth_crops, label)[0][:ENROLLED_PHOTOS]
                                                  for label in ENROLLED})
    yield server
    server.stop()


@pytest.fixture(scope="module")
def store(prepared, service_database_url):
    store = Store(service_database_url, prepared.data_dir, upgrade=False)
    yield store
    store.dispose()


def readiness(server: Server) -> dict:
    answer = server.client().get("/readyz")
    assert answer.status_code == 200, answer.text
    return answer.json()["status"]


def wait_for_recalibration(server: Server, key: str, after_id: int = 0, timeout: float = 240) -> dict:
    """Poll GET /v1/admin/recalibrate until a recalibration newer than `after_id` has ended."""
    deadline = time.monotonic() + timeout
    with server.client(key) as client:
        while True:
            answer = client.get("/v1/admin/recalibrate")
            record = answer.json() if answer.status_code == 200 else {}
            if record.get("id", 0) > after_id and record["status"] in ("done", "failed"):
                return record
            assert time.monotonic() < deadline, (answer.status_code, record)
            time.sleep(0.2)


def test_recalibrating_needs_an_admin_key_and_there_is_none_until_asked(server, keys):
    with server.client(keys.enroll) as client:
        assert_problem(client.post("/v1/admin/recalibrate"), 403)
        assert_problem(client.get("/v1/admin/recalibrate"), 403)
    with server.client(keys.admin) as client:
        assert_problem(client.get("/v1/admin/recalibrate"), 404, "no recalibration")
    status = readiness(server)
    assert status["recalibration"] is None and status["recalibrating"] is False
    assert status["last_recalibrated"] is None and status["calibration_source"] is None


def test_one_recalibration_at_a_time_and_identify_serves_what_it_wrote(server, keys, synth_crops):
    with server.client(keys.admin) as client:
        started = client.post("/v1/admin/recalibrate")
        assert started.status_code == 202, started.text
        assert started.json()["status"] == "queued" and started.json()["sample"] == SAMPLE
        assert_problem(client.post("/v1/admin/recalibrate"), 409, "already", type="recalibration-running")
    record = wait_for_recalibration(server, keys.admin)
    assert record["status"] == "done", record
    result = record["result"]
    status = readiness(server)
    assert result["source"] == "gallery-impostors" and result["sample"] == len(ENROLLED)  # one photo per tree
    assert result["gallery_images"] == status["indexed_images"] == len(ENROLLED) * ENROLLED_PHOTOS
    assert result["prefilter"] == status["prefilter"] and result["descriptor_model"] == "+".join(
        m for m in (status["descriptor_model"], status["companion_model"]) if m)
    assert status["threshold_source"] == "calibrated" and status["threshold"] == result["threshold"]
    assert status["calibration_source"] == "gallery-impostors" and status["calibration_stale"] is False
    assert status["recalibration"]["status"] == "done" and status["last_recalibrated"] == record["finished"]
    photo = split(synth_crops, ENROLLED[0])[1][0]
    with server.client(keys.identify) as client:
        answer = client.post("/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")})
    assert answer.status_code == 200, answer.text
    assert answer.json()["threshold"] == result["threshold"] and answer.json()["threshold_source"] == "calibrated"


def test_a_bulk_job_that_leaves_the_calibration_stale_recalibrates_upward_only(server, keys, store, synth_crops):
    first = wait_for_recalibration(server, keys.admin)
    validation = {k: v for k, v in first["result"].items() if k not in ("validation", "base_source", "sample")} | {
        "source": VALIDATION_SOURCE, "threshold": 60.0, "min_margin": 5.0, "gallery_images": 1,
        "positive_scores": [[90.0, 4.0], [120.0, 6.0]]}
    save_threshold(store, 60.0, validation)  # as `barkid calibrate` leaves it, on a 1-photo gallery
    status = readiness(server)
    assert status["calibration_source"] == VALIDATION_SOURCE and status["calibration_stale"] is True
    label = NEVER_ENROLLED[0]
    with server.client(keys.enroll) as client:
        files = [("photos", (f"{label}/{p.name}", p.read_bytes(), "image/jpeg")) for p in photos_of(synth_crops, label)[:2]]
        job = client.post("/v1/enrollments", files=files)
        assert job.status_code == 202, job.text
    record = wait_for_recalibration(server, keys.admin, after_id=first["id"])
    assert record["status"] == "done" and record["trigger"] == f"enrollment job {job.json()['id']}", record
    result = record["result"]
    assert result["base_source"] == VALIDATION_SOURCE and result["validation"]["threshold"] == 60.0
    assert result["threshold"] >= 60.0 and result["min_margin"] >= 5.0  # the gallery never lowers it
    assert result["gallery_images"] == len(ENROLLED) * ENROLLED_PHOTOS + 2
    status = readiness(server)
    assert status["calibration_stale"] is False and status["threshold"] == result["threshold"]

