"""Backpressure: a real `barkid serve` with one signature slot and no queue refuses what it cannot
start with 503 busy + Retry-After as a problem document, and answers the rest."""

from __future__ import annotations

import threading

import pytest

from tests.app.conftest import NEVER_ENROLLED, Server, assert_problem, photos_of


@pytest.fixture(scope="module")
def server(prepared):
    server = Server(prepared.data_dir, extra_env={"BARKID_SIGNATURE_SLOTS": "1", "BARKID_SIGNATURE_QUEUE": "0",
                                                   "BARKID_BUSY_RETRY_AFTER_S": "2"}).start()
    yield server
    server.stop()


def test_concurrent_identifies_beyond_the_slots_are_refused_with_retry_after(server, prepared, synth_crops):
    photo = photos_of(synth_crops, NEVER_ENROLLED[0])[0].read_bytes()
    start = threading.Barrier(8)
    answers: list = [None] * 8

    def identify(i: int) -> None:
        with server.client(prepared.keys.identify, timeout=120) as client:
            start.wait()
            answers[i] = client.post("/v1/identify", files={"photo": ("bark.jpg", photo, "image/jpeg")})

    threads = [threading.Thread(target=identify, args=(i,)) for i in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(180)
    statuses = sorted(a.status_code for a in answers)
    assert set(statuses) <= {200, 503}, statuses
    assert 200 in statuses and 503 in statuses, statuses
    for answer in answers:
        if answer.status_code == 503:
            assert answer.headers["Retry-After"] == "2"
            body = assert_problem(answer, 503, "busy", type="busy")
            assert body["retry_after_s"] == 2
        else:
            assert "novel" in answer.json()
