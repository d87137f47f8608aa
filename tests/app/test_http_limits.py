"""The request head is bounded before any route runs, on a real `barkid serve`: an oversized
request line or header block, or too many header fields, is a 431 problem; a head or a body sent
too slowly is a 408 problem; the server goes on answering others."""

from __future__ import annotations

import json
import socket
import time

import pytest

from tests.app.conftest import PROBLEM_BASE
from tests.support.server import Server

HEADER_TIMEOUT_S = 2
BODY_TIMEOUT_S = 2


@pytest.fixture(scope="module")
def server(prepared):
    server = Server(prepared.data_dir, extra_env={"BARKID_HEADER_TIMEOUT_S": str(HEADER_TIMEOUT_S),
                                                   "BARKID_BODY_TIMEOUT_S": str(BODY_TIMEOUT_S)}).start()
    yield server
    server.stop()


def _answer(sock: socket.socket) -> tuple[int, dict[str, str], dict]:
    """Read one answer until the server closes: (status, headers, problem document)."""
    data = b""
    while chunk := sock.recv(65536):
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:])
    return int(lines[0].split(" ")[1]), {k.lower(): v for k, v in headers.items()}, json.loads(body)


def _send_head(server: Server, head: bytes) -> tuple[int, dict[str, str], dict]:
    with socket.create_connection(("127.0.0.1", server.port), timeout=30) as sock:
        try:
            sock.sendall(head)
        except (BrokenPipeError, ConnectionResetError):
            pass  # refused before all of it was read: the answer is still there
        return _answer(sock)


def _trickle(server: Server, start: bytes, trickle: bytes, pause_s: float) -> tuple[int, dict, dict, int]:
    """Send `start`, then `trickle` a byte per `pause_s` until the server cuts in; the answer and
    the bytes of `trickle` sent."""
    sent = 0
    with socket.create_connection(("127.0.0.1", server.port), timeout=30) as sock:
        sock.sendall(start)
        try:
            for byte in trickle:
                sock.sendall(bytes([byte]))
                sent += 1
                time.sleep(pause_s)
        except (BrokenPipeError, ConnectionResetError):
            pass
        return (*_answer(sock), sent)


def _assert_problem(status: int, headers: dict[str, str], body: dict, expected: int, name: str) -> None:
    assert status == expected, body
    assert headers["content-type"] == "application/problem+json"
    assert body["status"] == expected and body["type"] == PROBLEM_BASE + name, body


def _still_serving(server: Server) -> None:
    with server.client() as client:
        assert client.get("/healthz").status_code == 200


@pytest.mark.parametrize("head", [
    b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * (8 * 1024 * 1024) + b"\r\n\r\n",
    b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + b"".join(b"X-%d: v\r\n" % i for i in range(20_000)) + b"\r\n",
    b"GET /healthz?" + b"q" * (64 * 1024) + b" HTTP/1.1\r\nHost: x\r\n\r\n",
])
def test_a_request_head_over_the_size_limit_is_431(server, head):
    status, headers, body = _send_head(server, head)
    _assert_problem(status, headers, body, 431, "request-headers-too-large")
    assert body["max_header_bytes"] == 32 * 1024
    _still_serving(server)


def test_more_header_fields_than_the_limit_is_431_though_they_are_small(server):
    head = b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + b"".join(b"X-%d: v\r\n" % i for i in range(150)) + b"\r\n"
    assert len(head) < 32 * 1024
    status, headers, body = _send_head(server, head)
    _assert_problem(status, headers, body, 431, "request-headers-too-large")
    assert "100 fields" in body["detail"]
    _still_serving(server)


def test_a_malformed_request_line_is_a_400_problem(server):
    status, headers, body = _send_head(server, b"GET\x00 / HTTP/1.1\r\nHost: x\r\n\r\n")
    _assert_problem(status, headers, body, 400, "bad-request")


def test_a_head_sent_a_byte_at_a_time_is_cut_off_with_408(server):
    trickle = b"X-Slow: " + b"a" * 200  # one byte every 0.1 s: 20 s if it were let through
    status, headers, body, sent = _trickle(server, b"GET /healthz HTTP/1.1\r\nHost: x\r\n", trickle, 0.1)
    _assert_problem(status, headers, body, 408, "request-timeout")
    assert sent < len(trickle), "the slow head was read to its end"
    _still_serving(server)


def test_an_idle_connection_that_never_sends_a_request_is_closed_without_an_answer(server):
    with socket.create_connection(("127.0.0.1", server.port), timeout=30) as sock:
        assert sock.recv(65536) == b""  # closed by the server, nothing sent


def test_a_body_sent_a_byte_at_a_time_is_cut_off_with_408(server, keys):
    trickle = b"a" * 400  # one byte every 0.05 s: 20 s if it were let through, 20 bytes/s
    head = (b"POST /v1/trees HTTP/1.1\r\nHost: x\r\nX-API-Key: " + keys.enroll.encode()
            + b"\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n")
    status, headers, body, sent = _trickle(server, head, trickle, 0.05)
    _assert_problem(status, headers, body, 408, "request-timeout")
    assert body["min_body_rate"] == 1024
    assert sent < len(trickle), "the slow body was read to its end"


def test_a_body_that_stalls_is_408_and_writes_nothing(server, keys):
    with socket.create_connection(("127.0.0.1", server.port), timeout=30) as sock:
        sock.sendall(b"POST /v1/trees HTTP/1.1\r\nHost: x\r\nX-API-Key: " + keys.enroll.encode()
                     + b"\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n"
                     + b'{"external_ref": "stalled')
        status, headers, body = _answer(sock)
    _assert_problem(status, headers, body, 408, "request-timeout")
    with server.client(keys.enroll) as client:
        assert client.get("/v1/trees", params={"external_ref": "stalled"}).json()["total"] == 0
