"""A retry after a lost answer replays, on PostgreSQL with a real `barkid serve`: the service is
SIGKILLed at the instant its answer to a multi-photo surface creation is being stored (the test
holds the key's row lock, so the service waits there, then kills it), and the retry with the same
Idempotency-Key is 201 with one whole surface, never 409 duplicate-image."""

from __future__ import annotations

import threading
import time

import httpx
import pytest
from sqlalchemy import text

from indexer.store.database import make_engine
from tests.app.conftest import ENROLLED, Server, database_env, files_under, query_rows, split

pytestmark = pytest.mark.parametrize("database_engine", ["postgres"], indirect=True, scope="module")

PHOTOS = 4


def wait_until(condition, what: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_a_kill_while_the_answer_is_stored_leaves_a_retry_that_creates_the_surface_whole(
        prepared, service_database_url, keys, synth_crops):
    photos = split(synth_crops, ENROLLED[0])[0][:PHOTOS]
    files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
    server = Server(prepared.data_dir, {**database_env(service_database_url), "BARKID_IDEMPOTENCY_LEASE_S": "1"})
    server.start(timeout=120)
    with server.client(keys.enroll) as client:
        tree_id = client.post("/v1/trees", json={"external_ref": "lost-answer"}).json()["id"]
    key = "lost-answer-1"
    headers = {"X-API-Key": keys.enroll, "Idempotency-Key": key}
    url = f"{server.url}/v1/trees/{tree_id}/surfaces"
    cut_off = threading.Thread(target=_post_ignoring_the_crash, args=(url, files, headers))
    engine = make_engine(service_database_url)
    try:
        with engine.connect() as lock:
            cut_off.start()
            wait_until(lambda: query_rows(service_database_url, "SELECT 1 FROM idempotency_keys WHERE "
                                          "idempotency_key = :key", key=key), "the key's claim")
            lock.execute(text("SELECT id FROM idempotency_keys WHERE idempotency_key = :key FOR UPDATE"),
                         {"key": key})  # the answer's write now waits on this transaction
            wait_until(lambda: query_rows(service_database_url, "SELECT 1 FROM pg_stat_activity WHERE "
                                          "wait_event_type = 'Lock' AND query ILIKE '%idempotency_keys%'"),
                       "the service to store its answer")
            server.kill()
            lock.rollback()
        cut_off.join()
    finally:
        engine.dispose()
    committed = query_rows(service_database_url, "SELECT count(i.id) FROM surfaces s JOIN images i ON "
                                                 "i.surface_id = s.id WHERE s.tree_id = :tree", tree=tree_id)
    assert committed in ([(0,)], [(PHOTOS,)])

    server.start(timeout=120)
    time.sleep(1.1)  # past the lease of the key the killed process held
    try:
        with server.client(keys.enroll) as client:
            retry = client.post(f"/v1/trees/{tree_id}/surfaces", files=files, headers=headers)
            surfaces = client.get(f"/v1/trees/{tree_id}").json()["surfaces"]
        referenced = {r[0] for r in query_rows(service_database_url, "SELECT path FROM images")}
    finally:
        server.stop()
    assert retry.status_code == 201, retry.text  # never 409 duplicate-image
    assert [s["image_count"] for s in surfaces] == [PHOTOS]
    assert retry.json()["id"] == surfaces[0]["id"]
    if committed == [(PHOTOS,)]:
        assert retry.headers.get("Idempotent-Replayed") == "true"
    stored = files_under(prepared.data_dir / "images")
    assert {p.removeprefix("images/") for p in referenced} <= stored


def _post_ignoring_the_crash(url: str, files, headers) -> None:
    try:
        httpx.post(url, files=files, headers=headers, timeout=120)
    except httpx.TransportError:
        pass  # the server was killed: the answer is lost
