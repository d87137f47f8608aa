"""Idempotency-Key against the real service: a write whose answer was lost is answered again from
the first attempt (also after a restart), never carried out twice; another request with the same
key is 422, the same one while the first runs is 409 or a replay; keys belong to one API key. On
SQLite and PostgreSQL (`-k postgres`)."""

from __future__ import annotations

import hashlib
import socket
import threading
import time
import uuid

import httpx
import pytest

from tests.app.conftest import DATABASE_ENGINES, Server, assert_problem, photos_of

SURFACE = "EL-tree-1_frame-1"

pytestmark = pytest.mark.parametrize("database_engine", DATABASE_ENGINES, indirect=True, scope="module")


def multipart(photos, boundary: str = "barkid-test-boundary") -> tuple[bytes, str]:
    """A multipart body with `photos` as files of the `photos` field, and its content type."""
    parts = []
    for path in photos:
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="photos"; filename="{path.name}"\r\n'
                     "Content-Type: image/jpeg\r\n\r\n".encode() + path.read_bytes() + b"\r\n")
    return b"".join(parts) + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def send_and_hang_up(server: Server, path: str, headers: dict[str, str], body: bytes) -> None:
    """Send a whole POST on a raw socket and close it without reading the answer (a lost answer)."""
    host, port = "127.0.0.1", server.port
    head = [f"POST {path} HTTP/1.1", f"Host: {host}:{port}", f"Content-Length: {len(body)}",
            *(f"{k}: {v}" for k, v in headers.items())]
    with socket.create_connection((host, port)) as sock:
        sock.sendall(("\r\n".join(head) + "\r\n\r\n").encode() + body)


def wait_for(condition, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.2)


def new_tree(client: httpx.Client, ref: str) -> int:
    answer = client.post("/v1/trees", json={"external_ref": ref})
    assert answer.status_code == 201, answer.text
    return answer.json()["id"]


def test_a_surface_whose_answer_was_lost_is_replayed_on_retry_even_after_a_restart(
        server, keys, synth_crops, prepared):
    photos = photos_of(synth_crops, SURFACE)[:2]
    key = str(uuid.uuid4())
    with server.client(keys.enroll) as client:
        tree_id = new_tree(client, "idem-lost-answer")
        body, content_type = multipart(photos)
        send_and_hang_up(server, f"/v1/trees/{tree_id}/surfaces",
                         {"X-API-Key": keys.enroll, "Idempotency-Key": key, "Content-Type": content_type}, body)
        wait_for(lambda: client.get(f"/v1/trees/{tree_id}").json()["image_count"] == 2)
        wait_for(lambda: client.post(f"/v1/trees/{tree_id}/surfaces", content=body,
                                     headers={"Idempotency-Key": key, "Content-Type": content_type}
                                     ).status_code != 409)
        retry = client.post(f"/v1/trees/{tree_id}/surfaces", content=body,
                            headers={"Idempotency-Key": key, "Content-Type": content_type})
        tree = client.get(f"/v1/trees/{tree_id}").json()
    assert retry.status_code == 201, retry.text
    assert retry.headers["Idempotent-Replayed"] == "true"
    assert [s["id"] for s in tree["surfaces"]] == [retry.json()["id"]]
    assert tree["surface_count"] == 1 and tree["image_count"] == 2
    assert [i["sha256"] for i in retry.json()["images"]] == [hashlib.sha256(p.read_bytes()).hexdigest()
                                                             for p in photos]

    server.stop()
    restarted = Server(prepared.data_dir, extra_env={k: v for k, v in server.env.items()
                                                     if k == "BARKID_DATABASE_URL"}).start()
    try:
        with restarted.client(keys.enroll) as client:
            again = client.post(f"/v1/trees/{tree_id}/surfaces", content=body,
                                headers={"Idempotency-Key": key, "Content-Type": content_type})
            tree = client.get(f"/v1/trees/{tree_id}").json()
    finally:
        restarted.stop()
        server.start()
    assert again.status_code == 201 and again.headers["Idempotent-Replayed"] == "true"
    assert again.json() == retry.json()
    assert tree["surface_count"] == 1 and tree["image_count"] == 2


def test_a_retried_tree_creation_gets_the_first_answer_and_creates_one_tree(server, keys):
    key = str(uuid.uuid4())
    body = {"external_ref": "idem-tree-retry", "species": "Acer saccharum"}
    with server.client(keys.enroll) as client:
        first = client.post("/v1/trees", json=body, headers={"Idempotency-Key": key})
        second = client.post("/v1/trees", json=body, headers={"Idempotency-Key": key})
        listed = client.get("/v1/trees", params={"external_ref": "idem-tree-retry"}).json()
    assert first.status_code == second.status_code == 201
    assert "Idempotent-Replayed" not in first.headers and second.headers["Idempotent-Replayed"] == "true"
    assert second.json() == first.json() and second.headers["Location"] == first.headers["Location"]
    assert listed["total"] == 1


def test_the_same_key_with_another_body_is_422_and_writes_nothing(server, keys):
    key = str(uuid.uuid4())
    with server.client(keys.enroll) as client:
        first = client.post("/v1/trees", json={"external_ref": "idem-reused-1"}, headers={"Idempotency-Key": key})
        other = client.post("/v1/trees", json={"external_ref": "idem-reused-2"}, headers={"Idempotency-Key": key})
        elsewhere = client.post(f"/v1/trees/{first.json()['id']}/surfaces",
                                files=[("photos", ("p.jpg", b"x"))], headers={"Idempotency-Key": key})
        listed = client.get("/v1/trees", params={"external_ref": "idem-reused-2"}).json()
    assert first.status_code == 201
    assert_problem(other, 422, "another request", type="idempotency-key-reused")
    assert_problem(elsewhere, 422, type="idempotency-key-reused")
    assert listed["total"] == 0


def test_the_same_key_sent_twice_at_once_is_carried_out_once(server, keys, synth_crops):
    photos = photos_of(synth_crops, "EL-tree-2_frame-1")[:3]
    key = str(uuid.uuid4())
    with server.client(keys.enroll) as client:
        tree_id = new_tree(client, "idem-concurrent")
    body, content_type = multipart(photos)
    answers: list[httpx.Response] = []

    def post() -> None:
        with server.client(keys.enroll) as client:
            answers.append(client.post(f"/v1/trees/{tree_id}/surfaces", content=body,
                                       headers={"Idempotency-Key": key, "Content-Type": content_type}))

    threads = [threading.Thread(target=post) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    with server.client(keys.enroll) as client:
        tree = client.get(f"/v1/trees/{tree_id}").json()
    statuses = sorted(a.status_code for a in answers)
    assert statuses in ([201, 201], [201, 409]), [a.text for a in answers]
    for answer in answers:
        if answer.status_code == 409:
            body_409 = assert_problem(answer, 409, type="idempotency-key-in-flight")
            assert int(answer.headers["Retry-After"]) == body_409["retry_after_s"] >= 1
    created = [a for a in answers if a.status_code == 201]
    assert len({a.json()["id"] for a in created}) == 1
    assert tree["surface_count"] == 1 and tree["image_count"] == 3


def test_keys_belong_to_one_api_key(server, keys):
    key = str(uuid.uuid4())
    with server.client(keys.enroll) as enroll, server.client(keys.admin) as admin:
        mine = enroll.post("/v1/trees", json={"external_ref": "idem-scope-1"}, headers={"Idempotency-Key": key})
        theirs = admin.post("/v1/trees", json={"external_ref": "idem-scope-2"}, headers={"Idempotency-Key": key})
    assert mine.status_code == theirs.status_code == 201
    assert "Idempotent-Replayed" not in theirs.headers and theirs.json()["id"] != mine.json()["id"]


def test_a_key_longer_than_255_characters_or_not_printable_is_422(server, keys):
    with server.client(keys.enroll) as client:
        long = client.post("/v1/trees", json={"external_ref": "idem-long"}, headers={"Idempotency-Key": "k" * 256})
        bad = client.post("/v1/trees", json={"external_ref": "idem-long"}, headers={"Idempotency-Key": "k\tk"})
        at_limit = client.post("/v1/trees", json={"external_ref": "idem-long"},
                               headers={"Idempotency-Key": "k" * 255})
    assert assert_problem(long, 422, "255", type="validation-error")["errors"][0]["loc"] == ["header",
                                                                                              "Idempotency-Key"]
    assert_problem(bad, 422, "printable", type="validation-error")
    assert at_limit.status_code == 201


def test_an_error_answer_is_replayed_too(server, keys):
    key = str(uuid.uuid4())
    with server.client(keys.enroll) as client:
        new_tree(client, "idem-error")
        taken = client.post("/v1/trees", json={"external_ref": "idem-error"}, headers={"Idempotency-Key": key})
        again = client.post("/v1/trees", json={"external_ref": "idem-error"}, headers={"Idempotency-Key": key})
    assert_problem(taken, 409, type="already-exists")
    assert_problem(again, 409, type="already-exists")
    assert again.headers["Idempotent-Replayed"] == "true"


def test_a_retry_built_again_with_another_multipart_boundary_is_the_same_request(server, keys, synth_crops):
    photos = photos_of(synth_crops, "RP-tree-1_frame-1")[:2]
    key = {"Idempotency-Key": str(uuid.uuid4())}
    with server.client(keys.enroll) as client:
        tree_id = new_tree(client, "idem-boundary")

        def upload(paths):  # httpx draws a new random boundary for every request
            return client.post(f"/v1/trees/{tree_id}/surfaces", headers=key,
                               files=[("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in paths])

        first, retry, other = upload(photos), upload(photos), upload(photos[:1])
        tree = client.get(f"/v1/trees/{tree_id}").json()
    assert first.request.headers["content-type"] != retry.request.headers["content-type"]
    assert first.status_code == retry.status_code == 201, retry.text
    assert retry.headers["Idempotent-Replayed"] == "true" and retry.json() == first.json()
    assert_problem(other, 422, type="idempotency-key-reused")
    assert tree["surface_count"] == 1 and tree["image_count"] == 2
