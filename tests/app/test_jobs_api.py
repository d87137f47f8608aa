"""Bulk jobs a client manages, on the real service: the job listing and a job's items in cursor
pages, cancel (after the photo in hand, kept across a restart), retry of failed and cancelled
items as a new job, and the end-of-job callback POSTed to a server on 127.0.0.1."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from tests.app.conftest import assert_problem, files_under, free_port, photos_of
from tests.support.server import Server

JUNK = b"\x00\x01 not a photo"
REAL_SURFACE = "EL-tree-1_frame-1"


class CallbackReceiver:
    """A tiny HTTP server in a thread: records every POST body; answers `statuses` in turn (then 204)."""

    def __init__(self, statuses: tuple[int, ...] = (), port: int = 0) -> None:
        self.bodies: list[dict] = []
        self.statuses = list(statuses)
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 (http.server's name)
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                receiver.bodies.append(json.loads(body))
                status = receiver.statuses.pop(0) if receiver.statuses else 204
                self.send_response(status)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args) -> None:
                pass

        self.http = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self.url = f"http://127.0.0.1:{self.http.server_address[1]}/jobs-ended"
        self.thread = threading.Thread(target=self.http.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.http.shutdown()
        self.http.server_close()


@pytest.fixture(scope="module")
def server(prepared):
    server = Server(prepared.data_dir, extra_env={"BARKID_CALLBACK_BACKOFF_S": "0.2",
                                                  "BARKID_CALLBACK_ATTEMPTS": "3"}).start()
    yield server
    server.stop()


def wait_for(client, job_id: int, until=lambda job: job["status"] not in ("queued", "running"),
             timeout: float = 180.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/v1/enrollments/{job_id}", params={"items": "false"}).json()
        if until(job):
            return job
        assert time.monotonic() < deadline, job
        time.sleep(0.05)


def junk_job(client, count: int = 1, **data) -> int:
    """A job of `count` photos that are no photos (each item fails fast, no signature computed)."""
    files = [("photos", (f"junk-tree_frame-1/junk-{i}.jpg", JUNK + bytes([i]), "image/jpeg")) for i in range(count)]
    answer = client.post("/v1/enrollments", files=files, data=data)
    assert answer.status_code == 202, answer.text
    return answer.json()["id"]


def real_job(client, crops, count: int, surface: str = REAL_SURFACE, **data) -> int:
    files = [("photos", (f"{surface}/{p.name}", p.read_bytes(), "image/jpeg"))
             for p in photos_of(crops, surface)[:count]]
    answer = client.post("/v1/enrollments", files=files, data=data)
    assert answer.status_code == 202, answer.text
    return answer.json()["id"]


def test_jobs_are_listed_newest_first_in_cursor_pages_with_a_next_link(server, keys):
    with server.client(keys.enroll) as client:
        made = [junk_job(client) for _ in range(3)]
        for job_id in made:
            wait_for(client, job_id)
        first = client.get("/v1/enrollments", params={"limit": 2})
        assert first.status_code == 200, first.text
        page = first.json()
        assert [j["id"] for j in page["jobs"]] == sorted(made, reverse=True)[:2]
        assert page["next_cursor"] and all(j.get("items") is None for j in page["jobs"])
        link = first.headers["link"]
        assert link.endswith('; rel="next"') and page["next_cursor"] in link
        seen = [j["id"] for j in page["jobs"]]
        url = link[1:link.index(">")]
        while url:  # follow the Link headers to the last page
            answer = client.get(url)
            assert answer.status_code == 200, answer.text
            seen += [j["id"] for j in answer.json()["jobs"]]
            url = answer.headers["link"][1:answer.headers["link"].index(">")] if "link" in answer.headers else None
            assert (answer.json()["next_cursor"] is None) == (url is None)
        assert seen == sorted(seen, reverse=True) and set(made) <= set(seen) and len(seen) == len(set(seen))

        failed = client.get("/v1/enrollments", params={"status": "failed", "limit": 1}).json()
        assert failed["jobs"][0]["status"] == "failed" and failed["next_cursor"]
        # A cursor is bound to its listing and filters; a made-up one is refused too.
        assert_problem(client.get("/v1/enrollments", params={"status": "done", "cursor": failed["next_cursor"]}),
                       422, "other filters", type="invalid-cursor")
        assert_problem(client.get("/v1/enrollments", params={"cursor": "bm90LWEtY3Vyc29y"}), 422,
                       type="invalid-cursor")
        assert_problem(client.get("/v1/enrollments", params={"status": "paused"}), 422, type="validation-error")
    with server.client(keys.identify) as field_app:
        assert_problem(field_app.get("/v1/enrollments"), 403, type="forbidden")


def test_items_of_a_job_are_paged_and_filtered_by_status(server, keys, synth_crops):
    photo = photos_of(synth_crops, "RP-tree-1_frame-1")[0]
    files = [("photos", ("RP-tree-1_frame-1/" + photo.name, photo.read_bytes(), "image/jpeg"))]
    files += [("photos", (f"RP-tree-1_frame-1/junk-{i}.jpg", JUNK + bytes([i]), "image/jpeg")) for i in range(3)]
    with server.client(keys.enroll) as client:
        accepted = client.post("/v1/enrollments", files=files)
        assert accepted.status_code == 202, accepted.text
        job_id = accepted.json()["id"]
        job = wait_for(client, job_id)
        assert (job["status"], job["done"], job["failed"]) == ("done", 1, 3)
        names: list[str] = []
        url, params = f"/v1/enrollments/{job_id}/items", {"status": "failed", "limit": 2}
        while True:
            answer = client.get(url, params=params)
            assert answer.status_code == 200, answer.text
            page = answer.json()
            assert page["job_id"] == job_id and all(i["status"] == "failed" and i["error"] for i in page["items"])
            names += [i["file_name"] for i in page["items"]]
            if page["next_cursor"] is None:
                break
            params = {**params, "cursor": page["next_cursor"]}
        assert names == [f"RP-tree-1_frame-1/junk-{i}.jpg" for i in range(3)]
        done = client.get(url, params={"status": "done"}).json()
        assert [i["image_id"] is not None for i in done["items"]] == [True] and done["next_cursor"] is None
        other = client.get(url, params={"status": "failed", "limit": 1}).json()["next_cursor"]
        assert_problem(client.get(url, params={"status": "done", "cursor": other}), 422, type="invalid-cursor")
        assert_problem(client.get("/v1/enrollments/987654321/items"), 404, type="not-found")


def test_a_cancel_stops_after_the_photo_in_hand_and_holds_across_a_restart(server, keys, synth_crops):
    with server.client(keys.enroll) as client:
        running = real_job(client, synth_crops, 12, surface="EL-tree-2_frame-1")
        queued = junk_job(client, 2)
        wait_for(client, running, until=lambda job: job["done"] >= 1)
        answer = client.post(f"/v1/enrollments/{running}/cancel")
        assert answer.status_code == 200, answer.text
        assert answer.json()["status"] == "cancelled"
        assert client.post(f"/v1/enrollments/{queued}/cancel").json()["status"] == "cancelled"
        time.sleep(3)  # the photo in hand is finished; nothing after it
        job = client.get(f"/v1/enrollments/{running}").json()
        assert job["status"] == "cancelled" and job["done"] >= 1 and job["cancelled"] >= 1, job
        assert job["done"] + job["cancelled"] == job["total"] == 12 and job["pending"] == 0
        assert {i["status"] for i in job["items"]} == {"done", "cancelled"}
        assert client.get(f"/v1/enrollments/{queued}").json()["cancelled"] == 2
        assert_problem(client.post(f"/v1/enrollments/{running}/cancel"), 409, "already ended", type="job-ended")
        assert_problem(client.post("/v1/enrollments/987654321/cancel"), 404, type="not-found")
    server.stop()
    server.start()
    with server.client(keys.enroll) as client:
        time.sleep(1.5)
        again = client.get(f"/v1/enrollments/{running}").json()
        assert (again["status"], again["done"], again["cancelled"]) == ("cancelled", job["done"], job["cancelled"])
        # The cancelled photos were kept: a retry enrolls them as a new job.
        retry = client.post(f"/v1/enrollments/{running}/retry")
        assert retry.status_code == 202, retry.text
        new = retry.json()
        assert new["retry_of"] == running and new["total"] == job["cancelled"]
        assert retry.headers["location"] == f"/v1/enrollments/{new['id']}"
        finished = wait_for(client, new["id"])
        assert (finished["status"], finished["done"]) == ("done", job["cancelled"])
        assert_problem(client.post(f"/v1/enrollments/{running}/retry"), 409, "no longer kept", type="nothing-to-retry")


def test_a_retry_enrolls_the_failed_items_again_as_a_new_job(server, keys, prepared):
    with server.client(keys.enroll) as client:
        original = junk_job(client, 3)
        ended = wait_for(client, original)
        assert (ended["status"], ended["failed"]) == ("failed", 3)
        retry = client.post(f"/v1/enrollments/{original}/retry")
        assert retry.status_code == 202, retry.text
        new = retry.json()
        assert new["retry_of"] == original and new["total"] == 3 and new["status"] in ("queued", "running", "failed")
        items = client.get(f"/v1/enrollments/{new['id']}/items").json()["items"]
        assert [i["file_name"] for i in items] == [f"junk-tree_frame-1/junk-{i}.jpg" for i in range(3)]
        assert wait_for(client, new["id"])["failed"] == 3  # junk fails again, with its reason
        # Each item is retried once: its photo moved to the new job.
        assert_problem(client.post(f"/v1/enrollments/{original}/retry"), 409, type="nothing-to-retry")
        busy = junk_job(client, 1)
        answer = client.post(f"/v1/enrollments/{busy}/retry")
        if answer.status_code == 409 and answer.json()["type"].endswith("job-not-ended"):
            assert answer.json()["job_status"] in ("queued", "running")
        wait_for(client, busy)
        assert_problem(client.post("/v1/enrollments/987654321/retry"), 404, type="not-found")
    with server.client(keys.identify) as field_app:
        assert_problem(field_app.post(f"/v1/enrollments/{original}/retry"), 403, type="forbidden")


def test_two_retries_of_one_job_at_once_make_one_new_job(server, keys):
    with server.client(keys.enroll) as client:
        original = junk_job(client, 4)
        wait_for(client, original)
    answers: list = []
    start = threading.Barrier(4)

    def retry() -> None:
        with server.client(keys.enroll) as own:
            start.wait()
            answers.append(own.post(f"/v1/enrollments/{original}/retry"))

    threads = [threading.Thread(target=retry) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    accepted = [a for a in answers if a.status_code == 202]
    assert len(answers) == 4 and len(accepted) == 1, [a.text for a in answers]
    for answer in answers:
        if answer.status_code != 202:
            assert_problem(answer, 409, type="nothing-to-retry")
    assert accepted[0].json()["total"] == 4
    with server.client(keys.enroll) as client:
        retries = [j for j in client.get("/v1/enrollments", params={"limit": 50}).json()["jobs"]
                   if j["retry_of"] == original]
        assert [j["id"] for j in retries] == [accepted[0].json()["id"]]
        wait_for(client, accepted[0].json()["id"])


def test_a_running_job_cannot_be_retried(server, keys, synth_crops):
    with server.client(keys.enroll) as client:
        job_id = real_job(client, synth_crops, 3, surface="EL-tree-1_frame-2")
        answer = client.post(f"/v1/enrollments/{job_id}/retry")
        body = assert_problem(answer, 409, "once it has ended", type="job-not-ended")
        assert body["job_status"] in ("queued", "running")
        wait_for(client, job_id)


def test_the_callback_is_posted_once_at_the_end_and_retried_until_it_is_answered(server, keys):
    receiver = CallbackReceiver(statuses=(500,))
    try:
        with server.client(keys.enroll) as client:
            job_id = junk_job(client, 2, callback_url=receiver.url)
            created = client.get(f"/v1/enrollments/{job_id}").json()
            assert created["callback_url"] == receiver.url and created["callback"]["state"] in ("pending", "delivered")
            job = wait_for(client, job_id, until=lambda job: (job["callback"] or {}).get("state") == "delivered",
                           timeout=30)
        assert job["callback"]["attempts"] == 2 and job["callback"]["last_status"] == 204
        assert job["callback"]["delivered_at"] is not None
        time.sleep(1.0)  # nothing more is sent once delivered
        assert len(receiver.bodies) == 2  # the 500, then the delivery
        summary = receiver.bodies[-1]
        assert (summary["id"], summary["status"], summary["failed"], summary["total"]) == (job_id, "failed", 2, 2)
    finally:
        receiver.close()


def test_a_callback_nobody_answers_is_given_up_and_the_service_carries_on(server, keys):
    nowhere = f"http://127.0.0.1:{free_port()}/nobody-listens"
    with server.client(keys.enroll) as client:
        job_id = junk_job(client, 1, callback_url=nowhere)
        job = wait_for(client, job_id, until=lambda job: (job["callback"] or {}).get("state") == "failed", timeout=30)
        assert job["callback"]["attempts"] == 3 and job["callback"]["last_status"] is None
        assert "Connect" in job["callback"]["last_error"]
        assert client.get("/healthz").status_code == 200
        assert wait_for(client, junk_job(client, 1))["status"] == "failed"  # the worker carries on


def test_a_callback_still_pending_at_a_restart_is_delivered_after_it(server, keys, prepared):
    port = free_port()
    url = f"http://127.0.0.1:{port}/after-restart"
    server.stop()
    slow = Server(prepared.data_dir, extra_env={"BARKID_CALLBACK_BACKOFF_S": "600"}).start()
    try:
        with slow.client(keys.enroll) as client:  # nobody listens yet: the first try fails, the next is in 10 min
            job_id = junk_job(client, 1, callback_url=url)
            job = wait_for(client, job_id, until=lambda job: (job["callback"] or {}).get("attempts") == 1, timeout=30)
            assert job["callback"]["state"] == "pending" and job["callback"]["last_status"] is None
    finally:
        slow.stop()
    receiver = CallbackReceiver(port=port)
    try:
        server.start()
        with server.client(keys.enroll) as client:
            job = wait_for(client, job_id, until=lambda job: job["callback"]["state"] != "pending", timeout=30)
        assert (job["callback"]["state"], job["callback"]["attempts"]) == ("delivered", 2)
        assert [body["id"] for body in receiver.bodies] == [job_id]
    finally:
        receiver.close()


@pytest.mark.parametrize("url", ["ftp://example.org/x", "http://", "https://exa mple.org/", "file:///etc/passwd",
                                 "http://example.org:99999/", "javascript:alert(1)"])
def test_a_bad_callback_url_is_refused_before_anything_is_staged(server, keys, prepared, url):
    uploads = prepared.data_dir / "uploads"
    with server.client(keys.enroll) as client:
        jobs_before, files_before = client.get("/v1/enrollments", params={"limit": 1}).json()["jobs"], files_under(uploads)
        answer = client.post("/v1/enrollments", files=[("photos", ("t_frame-1/a.jpg", JUNK, "image/jpeg"))],
                             data={"callback_url": url})
        if answer.status_code == 400:
            assert_problem(answer, 400, "callback_url", type="bad-request")
        else:  # not even the field's pattern (http/https, no spaces)
            body = assert_problem(answer, 422, type="validation-error")
            assert body["errors"][0]["loc"] == ["body", "callback_url"]
        assert client.get("/v1/enrollments", params={"limit": 1}).json()["jobs"] == jobs_before
    assert files_under(uploads) == files_before
