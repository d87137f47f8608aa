"""Crash and restart of the real service: SIGKILL during a bulk enrollment and during a
multi-photo surface creation, a restart that cannot resume, and a deleted index file. The tests
run in order on one data directory."""

from __future__ import annotations

import io
import json
import sqlite3
import threading
import time
import zipfile

import cv2
import httpx
import pytest

from indexer.store.bow_index import BowIndex
from tests.app.conftest import database_snapshot, files_under, split
from tests.support.server import Server

SURFACES = ("EL-tree-1_frame-1", "EL-tree-1_frame-2", "EL-tree-2_frame-1", "EL-tree-2_frame-2",
            "RP-tree-1_frame-1", "RP-tree-1_frame-2")


@pytest.fixture(scope="module")
def server(prepared):
    server = Server(prepared.data_dir)
    yield server
    server.stop()


def zip_of(photos_by_surface: dict[str, list]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as z:
        for surface, photos in photos_by_surface.items():
            for p in photos:
                z.write(p, f"{surface}/{p.name}")
    return buffer.getvalue()


def wait_for_job(client, job_id: int, until, timeout: float = 180.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/v1/enrollments/{job_id}").json()
        if until(job):
            return job
        assert time.monotonic() < deadline, job
        time.sleep(0.05)


def query(database, sql: str, *args):
    with sqlite3.connect(f"file:{database}?mode=ro", uri=True) as db:
        return db.execute(sql, args).fetchall()


def index_matches_database(server: Server) -> None:
    """After a graceful stop: the index file holds exactly the images that have a signature row,
    at the database's generation (no half-enrolled photo either way)."""
    index = BowIndex.load(server.data_dir / "barkid.bow.faiss")
    signature_images = {r[0] for r in query(server.database, "SELECT image_id FROM signatures")}
    images = {r[0] for r in query(server.database, "SELECT id FROM images")}
    generation = int(query(server.database, "SELECT value FROM settings WHERE key='index_generation'")[0][0])
    assert index.ids() == signature_images == images
    assert index.generation == generation


def test_sigkill_during_bulk_enrollment_loses_no_acknowledged_photo(server, prepared, synth_crops):
    keys = prepared.keys
    photos = {s: split(synth_crops, s)[0] for s in SURFACES}
    total = sum(len(p) for p in photos.values())
    server.start()
    with server.client(keys.enroll) as client:
        accepted = client.post("/v1/enrollments", files={"archive": ("bulk.zip", zip_of(photos), "application/zip")})
        assert accepted.status_code == 202, accepted.text
        job_id = accepted.json()["id"]
        at_kill = wait_for_job(client, job_id, lambda j: j["done"] >= 3)
    server.kill()
    print(f"killed with {at_kill['done']}/{total} photos enrolled")
    assert at_kill["done"] < total, "the job finished before the kill; nothing was tested"

    server.start()
    with server.client(keys.enroll) as client:
        job = wait_for_job(client, job_id, lambda j: j["status"] not in ("queued", "running"))
        ready = client.get("/readyz")
    assert job["status"] == "done", job
    assert (job["total"], job["done"], job["failed"]) == (total, total, 0)
    assert ready.status_code == 200, ready.text
    (params,) = query(server.database, "SELECT params FROM enrollment_jobs WHERE id = ?", job_id)[0]
    assert json.loads(params)["resumed"] == 1
    # Every acknowledged photo is enrolled exactly once, on the surface of its folder.
    rows = query(server.database, "SELECT s.label, count(*) FROM images i JOIN surfaces s ON s.id = i.surface_id "
                                  "GROUP BY s.label")
    assert dict(rows) == {s: len(p) for s, p in photos.items()}
    assert {i["image_id"] for i in job["items"]} == {r[0] for r in query(server.database, "SELECT id FROM images")}
    assert not files_under(server.data_dir / "uploads")
    server.stop()
    index_matches_database(server)


def test_a_job_that_cannot_resume_is_failed_with_the_reason(server, prepared, synth_crops):
    keys = prepared.keys
    held_out = {s: split(synth_crops, s)[1][:1] for s in SURFACES}  # one held-out photo per surface
    server.start()
    with server.client(keys.enroll) as client:
        accepted = client.post("/v1/enrollments", files={"archive": ("more.zip", zip_of(held_out), "application/zip")})
        assert accepted.status_code == 202
        job_id = accepted.json()["id"]
    server.kill()  # right after the 202: the photos are staged and queued, few or none enrolled
    images_before = database_snapshot(server.database)["images"]

    # Restarted with a descriptor that has no vocabulary: the model cannot load, the job cannot run.
    stuck = Server(server.data_dir, {"BARKID_DESCRIPTOR": "rootsift"})
    stuck.start()
    try:
        with stuck.client(keys.enroll) as client:
            job = client.get(f"/v1/enrollments/{job_id}").json()
            ready = client.get("/readyz")
    finally:
        stuck.stop()
    assert job["status"] == "failed"
    assert "cannot resume after restart" in job["error"] and "vocabulary" in job["error"]
    for item in job["items"]:
        assert item["status"] in ("done", "failed")
        assert (item["status"] == "done") == (item["image_id"] is not None)
        if item["status"] == "failed":
            assert "cannot resume" in item["error"]
    assert sum(i["status"] == "done" for i in job["items"]) == images_before - sum(
        len(split(synth_crops, s)[0]) for s in SURFACES)
    assert ready.status_code == 503 and not ready.json()["checks"]["model"]
    # The failed photos are kept for a retry once the model is back (keep_failed_photos_hours).
    failed = [i for i in job["items"] if i["status"] == "failed"]
    assert len(files_under(server.data_dir / "uploads")) == len(failed)


def test_index_is_rebuilt_after_its_file_is_deleted(server, prepared, synth_crops):
    index_file = server.data_dir / "barkid.bow.faiss"
    assert index_file.exists()
    index_file.unlink()
    server.start()
    with server.client(prepared.keys.identify) as client:
        ready = client.get("/readyz")
        photo = split(synth_crops, "RP-tree-1_frame-1")[1][1]  # never uploaded
        answer = client.post("/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")})
    assert ready.status_code == 200 and ready.json()["ready"], ready.text
    assert ready.json()["status"]["indexed_images"] == database_snapshot(server.database)["images"]
    assert index_file.exists()
    assert answer.status_code == 200
    best = answer.json()["candidates"][0]
    assert (best["external_ref"], best["surface_label"]) == ("RP-tree-1", "RP-tree-1_frame-1")


def _new_photos(synth_crops, quality: int, count: int) -> list[tuple[str, bytes]]:
    """`count` photos no other test enrolled: enrolled crops encoded again at JPEG `quality`."""
    sources = split(synth_crops, "EL-tree-2_frame-1")[0][:count]
    return [(f"q{quality}-{p.name}", cv2.imencode(".jpg", cv2.imread(str(p)), [cv2.IMWRITE_JPEG_QUALITY, quality])[1]
             .tobytes()) for p in sources]


def _kill_when_committed(server: Server, tree_id: int, timeout: float = 120.0) -> None:
    """SIGKILL `server` the moment a surface of `tree_id` holds committed photos: the instant between
    the write's commit and its answer."""
    deadline = time.monotonic() + timeout
    with sqlite3.connect(f"file:{server.database}?mode=ro", uri=True) as db:
        while not db.execute("SELECT count(*) FROM images i JOIN surfaces s ON s.id = i.surface_id "
                             "WHERE s.tree_id = ?", (tree_id,)).fetchone()[0]:
            assert time.monotonic() < deadline, "the surface was never committed"
            time.sleep(0.001)
    server.kill()


@pytest.mark.parametrize("kill_after, quality",
                         [(0.5, 91), (2.0, 92), (4.0, 93), (12.0, 94), ("commit", 95), ("commit", 96)])
def test_sigkill_during_multi_photo_surface_creation_leaves_all_or_none_and_the_retry_replays_or_creates_it(
        server, prepared, synth_crops, kill_after, quality):
    server.stop()  # the module's server: one process on the data directory at a time
    keys = prepared.keys
    photos = _new_photos(synth_crops, quality, 6)
    files = [("photos", (name, data, "image/jpeg")) for name, data in photos]
    retried = Server(prepared.data_dir, {"BARKID_IDEMPOTENCY_LEASE_S": "1"}).start()
    with retried.client(keys.enroll) as client:
        tree_id = client.post("/v1/trees", json={"external_ref": f"crash-surface-{quality}"}).json()["id"]
    headers = {"X-API-Key": keys.enroll, "Idempotency-Key": f"crash-surface-{quality}"}
    answered: list[int] = []
    cut_off = threading.Thread(target=_post_ignoring_the_crash,
                               args=(f"{retried.url}/v1/trees/{tree_id}/surfaces", files, headers, answered))
    cut_off.start()
    if kill_after == "commit":
        _kill_when_committed(retried, tree_id)
    else:
        time.sleep(kill_after)
        retried.kill()
    cut_off.join()
    counts = query(retried.database, "SELECT count(i.id) FROM surfaces s LEFT JOIN images i ON i.surface_id = s.id "
                                     "WHERE s.tree_id = ? GROUP BY s.id", tree_id)
    print(f"killed after {kill_after} (answer: {answered or 'lost'}): surfaces with {counts} photos")
    assert counts in ([], [(len(photos),)])

    retried.start()
    time.sleep(1.1)  # past the lease of the key the killed process held
    with retried.client(keys.enroll) as client:
        retry = client.post(f"/v1/trees/{tree_id}/surfaces", files=files, headers=headers)
        surfaces = client.get(f"/v1/trees/{tree_id}").json()["surfaces"]
    referenced = {r[0] for r in query(retried.database, "SELECT path FROM images")}
    retried.stop()
    # Never 409 duplicate-image: the answer was committed with the surface, or neither was.
    assert retry.status_code == 201, retry.text
    assert [s["image_count"] for s in surfaces] == [len(photos)]
    assert retry.json()["id"] == surfaces[0]["id"]
    assert len(retry.json()["images"]) == len(photos)
    if counts:  # committed before the kill: the retry is the stored answer
        assert retry.headers.get("Idempotent-Replayed") == "true", retry.headers
    assert files_under(retried.data_dir / "images") == {p.removeprefix("images/") for p in referenced}


def _post_ignoring_the_crash(url: str, files, headers, answered: list[int]) -> None:
    try:
        answered.append(httpx.post(url, files=files, headers=headers, timeout=60).status_code)
    except httpx.TransportError:
        pass  # the server was killed: the answer is lost
