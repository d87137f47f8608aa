"""A retry after a lost answer replays, on PostgreSQL with a real `barkid serve`: the service is
SIGKILLed at the instant its answer to a write is being stored (the test holds the key's row
lock, so the service waits there, then kills it), and the retry with the same Idempotency-Key
creates the write whole or replays it: one whole surface, never 409 duplicate-image; one tree,
never 409 already-exists; one bulk job, never a second."""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager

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


@contextmanager
def slow_inserts(database_url: str, table: str | None):
    """Every INSERT into `table` sleeps 2 s in its transaction (a test trigger, dropped after): a
    write that takes milliseconds leaves the test time to lock its key's row before its answer."""
    if table is None:
        yield
        return
    engine = make_engine(database_url)
    try:
        with engine.begin() as ddl:
            ddl.execute(text("CREATE OR REPLACE FUNCTION slow_insert() RETURNS trigger AS "
                             "$$ BEGIN PERFORM pg_sleep(2); RETURN NEW; END $$ LANGUAGE plpgsql"))
            ddl.execute(text(f"CREATE TRIGGER slow_insert BEFORE INSERT ON {table} "
                             "FOR EACH ROW EXECUTE FUNCTION slow_insert()"))
        yield
    finally:
        with engine.begin() as ddl:
            ddl.execute(text(f"DROP TRIGGER IF EXISTS slow_insert ON {table}"))
        engine.dispose()


def kill_while_the_answer_is_stored(server: Server, database_url: str, path: str, key: str, api_key: str,
                                    slow_table: str | None = None, **request) -> None:
    """POST `request` to `path` with `key` while the test holds the key's row lock, and SIGKILL the
    service once its answer's write waits on that lock (`slow_table`: `slow_inserts` on it)."""
    headers = {"X-API-Key": api_key, "Idempotency-Key": key}
    cut_off = threading.Thread(target=_post_ignoring_the_crash, args=(f"{server.url}{path}", headers), kwargs=request)
    engine = make_engine(database_url)
    try:
        with slow_inserts(database_url, slow_table), engine.connect() as lock:
            cut_off.start()
            wait_until(lambda: query_rows(database_url, "SELECT 1 FROM idempotency_keys WHERE "
                                          "idempotency_key = :key", key=key), "the key's claim")
            lock.execute(text("SELECT id FROM idempotency_keys WHERE idempotency_key = :key FOR UPDATE"),
                         {"key": key})  # the answer's write now waits on this transaction
            wait_until(lambda: query_rows(database_url, "SELECT 1 FROM pg_stat_activity WHERE "
                                          "wait_event_type = 'Lock' AND query ILIKE '%idempotency_keys%'"),
                       "the service to store its answer")
            server.kill()
            lock.rollback()
        cut_off.join()
    finally:
        engine.dispose()


def retry_after_restart(server: Server, api_key: str, key: str, path: str, **request) -> httpx.Response:
    """The same request again, with the same key, once the killed process's lease has passed."""
    server.start(timeout=120)
    time.sleep(1.1)  # past the lease of the key the killed process held
    with server.client(api_key) as client:
        return client.post(path, headers={"Idempotency-Key": key}, **request)


def lease_of_one_second(prepared, service_database_url) -> Server:
    server = Server(prepared.data_dir, {**database_env(service_database_url), "BARKID_IDEMPOTENCY_LEASE_S": "1"})
    return server.start(timeout=120)


def test_a_kill_while_the_answer_is_stored_leaves_a_retry_that_creates_the_surface_whole(
        prepared, service_database_url, keys, synth_crops):
    photos = split(synth_crops, ENROLLED[0])[0][:PHOTOS]
    files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
    server = lease_of_one_second(prepared, service_database_url)
    with server.client(keys.enroll) as client:
        tree_id = client.post("/v1/trees", json={"external_ref": "lost-answer"}).json()["id"]
    key, path = "lost-answer-1", f"/v1/trees/{tree_id}/surfaces"
    kill_while_the_answer_is_stored(server, service_database_url, path, key, keys.enroll, files=files)
    committed = query_rows(service_database_url, "SELECT count(i.id) FROM surfaces s JOIN images i ON "
                                                 "i.surface_id = s.id WHERE s.tree_id = :tree", tree=tree_id)
    assert committed in ([(0,)], [(PHOTOS,)])
    try:
        retry = retry_after_restart(server, keys.enroll, key, path, files=files)
        with server.client(keys.enroll) as client:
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


def test_a_kill_while_a_new_trees_answer_is_stored_leaves_a_retry_that_creates_it_not_a_conflict(
        prepared, service_database_url, keys):
    body = {"external_ref": "lost-tree-answer", "species": "Ulmus"}
    server = lease_of_one_second(prepared, service_database_url)
    key = "lost-tree-1"
    kill_while_the_answer_is_stored(server, service_database_url, "/v1/trees", key, keys.enroll,
                                    slow_table="trees", json=body)
    committed = query_rows(service_database_url, "SELECT count(*) FROM trees WHERE external_ref = :ref",
                           ref=body["external_ref"])
    assert committed == [(0,)]  # the tree commits with its answer, and the kill came before both
    try:
        retry = retry_after_restart(server, keys.enroll, key, "/v1/trees", json=body)
        with server.client(keys.enroll) as client:
            replay = client.post("/v1/trees", json=body, headers={"Idempotency-Key": key})
    finally:
        server.stop()
    assert retry.status_code == 201, retry.text  # never 409 already-exists
    assert retry.headers["Location"] == f"/v1/trees/{retry.json()['id']}" and retry.headers["ETag"]
    assert replay.status_code == 201 and replay.headers.get("Idempotent-Replayed") == "true"
    assert replay.content == retry.content and replay.headers["Location"] == retry.headers["Location"]
    assert query_rows(service_database_url, "SELECT count(*) FROM trees WHERE external_ref = :ref",
                      ref=body["external_ref"]) == [(1,)]


def test_a_kill_while_a_bulk_jobs_answer_is_stored_leaves_a_retry_that_queues_one_job(
        prepared, service_database_url, keys, synth_crops):
    photos = split(synth_crops, ENROLLED[1])[0][:2]
    files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
    form = {"tree": "lost-bulk-answer", "surface": "lost-bulk-answer_frame-1"}
    jobs_before = query_rows(service_database_url, "SELECT count(*) FROM enrollment_jobs")[0][0]
    server = lease_of_one_second(prepared, service_database_url)
    key = "lost-bulk-1"
    kill_while_the_answer_is_stored(server, service_database_url, "/v1/enrollments", key, keys.enroll,
                                    slow_table="enrollment_jobs", files=files, data=form)
    assert query_rows(service_database_url, "SELECT count(*) FROM enrollment_jobs") == [(jobs_before,)]
    try:
        retry = retry_after_restart(server, keys.enroll, key, "/v1/enrollments", files=files, data=form)
        with server.client(keys.enroll) as client:
            replay = client.post("/v1/enrollments", files=files, data=form, headers={"Idempotency-Key": key})
    finally:
        server.stop()
    assert retry.status_code == 202, retry.text
    assert retry.headers["Location"] == f"/v1/enrollments/{retry.json()['id']}"
    assert replay.status_code == 202 and replay.headers.get("Idempotent-Replayed") == "true"
    assert replay.json()["id"] == retry.json()["id"]
    assert query_rows(service_database_url, "SELECT count(*) FROM enrollment_jobs") == [(jobs_before + 1,)]


def _post_ignoring_the_crash(url: str, headers, **request) -> None:
    try:
        httpx.post(url, headers=headers, timeout=120, **request)
    except httpx.TransportError:
        pass  # the server was killed: the answer is lost
