"""What a hostile or careless client gets from a real `barkid serve`: keys checked before bodies are
read, a 4xx (never a 500) for ids, photos, names and bodies out of range, and a complete `Allow`."""

from __future__ import annotations

import select
import socket
import time

import cv2
import numpy as np
import pytest

from tests.app.conftest import NEVER_ENROLLED, assert_problem, database_snapshot, files_under, photos_of

TOO_BIG_ID = 2**63  # one past SQLite's largest INTEGER


@pytest.fixture(scope="module")
def tree_id(server, keys) -> int:
    with server.client(keys.enroll) as client:
        answer = client.post("/v1/trees", json={"external_ref": "hostile-input-tree"})
    assert answer.status_code == 201, answer.text
    return answer.json()["id"]


def _error(answer, status: int, *words: str, type: str | None = None) -> dict:
    return assert_problem(answer, status, *words, type=type)


def _png(width: int, height: int) -> bytes:
    ok, png = cv2.imencode(".png", np.full((height, width, 3), 128, np.uint8))
    assert ok
    return png.tobytes()


def _upload_until_answered(port: int, head: str, limit: int = 8 * 1024 * 1024) -> tuple[int, int]:
    """Stream a body in 256 kB blocks, pausing before each for an early answer (at most `limit`
    bytes); returns (status, body bytes sent before the answer)."""
    block = b"0" * (256 * 1024)
    sent = 0
    response = b""
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        sock.sendall(head.encode())
        try:
            while sent < limit and not select.select([sock], [], [], 0.5)[0]:
                sock.sendall(block)
                sent += len(block)
        except (BrokenPipeError, ConnectionResetError):
            pass
        while b"\r\n" not in response:
            data = sock.recv(4096)
            if not data:
                break
            response += data
    assert response, f"no answer after {sent} bytes sent"
    return int(response.split(b" ", 2)[1]), sent


@pytest.mark.parametrize("path, key, status", [
    ("/v1/enrollments", None, 401),
    ("/v1/enrollments", "bk_not-a-real-key", 401),
    ("/v1/enrollments", "identify", 403),
    ("/v1/trees/1/surfaces", None, 401),
    ("/v1/surfaces/1/images", "identify", 403),
])
def test_a_body_without_a_key_for_its_route_is_refused_before_it_is_read(server, keys, path, key, status):
    key = getattr(keys, key, key) if key else None
    uploads = server.data_dir / "uploads"
    before = files_under(uploads)
    head = (f"POST {path} HTTP/1.1\r\nHost: x\r\n" + (f"X-API-Key: {key}\r\n" if key else "")
            + "Content-Type: multipart/form-data; boundary=b\r\n"
            f"Content-Length: {200 * 1024 * 1024}\r\n\r\n")
    answer, sent = _upload_until_answered(server.port, head)
    assert answer == status
    assert sent < 1024 * 1024  # of the 200 MB announced
    assert files_under(uploads) - before == set()


def test_ids_beyond_the_database_integer_range_are_422_on_every_route(server, keys):
    photo = [("photos", ("p.png", _png(64, 64), "image/png"))]
    calls = [
        ("GET", f"/v1/trees/{TOO_BIG_ID}", {}),
        ("DELETE", f"/v1/trees/{TOO_BIG_ID}", {}),
        ("GET", f"/v1/trees?offset={TOO_BIG_ID}", {}),
        ("POST", f"/v1/trees/{TOO_BIG_ID}/surfaces", {"files": photo}),
        ("GET", f"/v1/surfaces/{TOO_BIG_ID}", {}),
        ("DELETE", f"/v1/surfaces/{TOO_BIG_ID}", {}),
        ("POST", f"/v1/surfaces/{TOO_BIG_ID}/images", {"files": photo}),
        ("GET", f"/v1/images/{TOO_BIG_ID}", {}),
        ("DELETE", f"/v1/images/{TOO_BIG_ID}", {}),
        ("GET", f"/v1/images/{TOO_BIG_ID}/matches?against=1", {}),
        ("GET", f"/v1/images/1/matches?against={TOO_BIG_ID}", {}),
        ("GET", f"/v1/enrollments/{TOO_BIG_ID}", {}),
        ("POST", "/v1/enrollments", {"files": photo, "data": {"surface_id": str(TOO_BIG_ID)}}),
    ]
    before = database_snapshot(server.database)
    with server.client(keys.admin) as client:
        for method, path, body in calls:
            problem = _error(client.request(method, path, **body), 422, "less than or equal to 9223372036854775807",
                             type="validation-error")
            assert problem["errors"][0]["type"] == "less_than_equal", problem
        _error(client.get(f"/v1/trees/{TOO_BIG_ID - 1}"), 404, "does not exist")
    assert database_snapshot(server.database) == before


@pytest.mark.parametrize("width, height", [(15, 15), (400, 8), (1, 1)])
def test_photos_too_small_for_a_signature_are_400_with_the_minimum_side(server, keys, tree_id, width, height):
    photo = _png(width, height)
    before = database_snapshot(server.database)
    with server.client(keys.enroll) as client:
        _error(client.post("/v1/identify", files={"photo": ("p.png", photo, "image/png")}), 400,
               "too small", "at least 16 px", type="photo-too-small")
        _error(client.post(f"/v1/trees/{tree_id}/surfaces", files=[("photos", ("p.png", photo, "image/png"))]),
               400, "too small", f"{width}x{height}", type="photo-too-small")
    assert database_snapshot(server.database) == before


@pytest.mark.parametrize("body", [b'{"external_ref": "\xff"}', b"[" * 100_000, b'{"external_ref": "x"'])
def test_a_tree_body_that_is_not_json_is_422(server, keys, body):
    with server.client(keys.enroll) as client:
        answer = client.post("/v1/trees", content=body, headers={"Content-Type": "application/json"})
    error = _error(answer, 422, "invalid request", type="validation-error")
    assert error["errors"][0]["type"] == "json_invalid"


@pytest.mark.parametrize("method, path, template", [
    ("OPTIONS", "/v1/trees", "/v1/trees"),
    ("PUT", "/v1/trees", "/v1/trees"),
    ("OPTIONS", "/v1/trees/1", "/v1/trees/{tree_id}"),
    ("PUT", "/v1/surfaces/1", "/v1/surfaces/{surface_id}"),
    ("OPTIONS", "/v1/identify", "/v1/identify"),
])
def test_a_method_the_path_does_not_serve_is_405_listing_every_method_it_does(server, method, path, template):
    with server.client() as client:
        served = sorted(m.upper() for m in client.get("/openapi.json").json()["paths"][template])
        answer = client.request(method, path)
    assert method not in served
    problem = _error(answer, 405, method, type="method-not-allowed")
    assert answer.headers["Allow"] == ", ".join(served)
    assert problem["allowed"] == served


def test_a_bulk_photo_with_a_very_long_name_is_accepted_and_enrolled(server, keys, synth_crops):
    photo = photos_of(synth_crops, NEVER_ENROLLED[0])[0]
    name = "bark " + "x" * 300 + ".jpg"  # over the 255-byte limit of a file name
    with server.client(keys.enroll) as client:
        answer = client.post("/v1/enrollments", files=[("photos", (name, photo.read_bytes(), "image/jpeg"))],
                             data={"surface": "hostile-long-name_frame-1"})
        assert answer.status_code == 202, answer.text
        deadline = time.monotonic() + 120
        while (job := client.get(answer.headers["Location"]).json())["status"] not in ("done", "failed"):
            assert time.monotonic() < deadline, job
            time.sleep(0.5)
    assert job["status"] == "done" and job["done"] == 1, job
    assert job["items"][0]["file_name"] == name
