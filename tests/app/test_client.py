"""`barkid client` against a real `barkid serve`: the CLI run as a subprocess enrolls a folder
with --wait, identifies held-out photos (with and without a location), lists jobs, prints
problem documents, retries while the service is down, and keeps one Idempotency-Key per write."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
import pytest

from app import client as app_client
from app.client import Client
from tests.app.conftest import REPO, free_port, split

SURFACE = "EL-tree-1_frame-1"
LOCATION = ("46.8", "-71.2")
MODEL_LIBRARIES = {"torch", "onnxruntime", "faiss", "cv2", "numpy", "sqlalchemy", "fastapi", "uvicorn"}


def run_client(server, key: str | None, *args: str, url: str | None = None, timeout: float = 180):
    """`barkid client ARGS` in a subprocess, with BARKID_URL and BARKID_API_KEY set."""
    env = {k: v for k, v in os.environ.items() if k not in {"BARKID_API_KEY", "BARKID_URL"}}
    env["BARKID_URL"] = url or server.url
    if key is not None:
        env["BARKID_API_KEY"] = key
    return subprocess.run([sys.executable, "-m", "app.cli", "client", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def surface_folder(synth_crops: Path, tmp_path_factory) -> Path:
    """A Bark-Id surface folder of enrolled photos, with a mask and a text file that are no photos."""
    folder = tmp_path_factory.mktemp("field") / SURFACE
    folder.mkdir()
    enrolled, _ = split(synth_crops, SURFACE)
    for photo in enrolled:
        shutil.copy(photo, folder / photo.name)
    (folder / f"{enrolled[0].stem}_mask.png").write_bytes((synth_crops / SURFACE / enrolled[0].name).read_bytes())
    (folder / "notes.txt").write_text("north side, 1.3 m")
    return folder


@pytest.fixture(scope="module")
def enrolled(server, keys, surface_folder: Path):
    """`barkid client enroll EL-tree-1 FOLDER --wait` once for the module: (result, photo count)."""
    result = run_client(server, keys.enroll, "enroll", "EL-tree-1", str(surface_folder), "--wait",
                        "--lat", LOCATION[0], "--lon", LOCATION[1], "--poll", "0.3")
    return result, len(list(surface_folder.glob("*.jpg")))


def test_client_import_loads_no_model_or_server_library():
    code = ("import json, sys; import app.client; "
            f"print(json.dumps(sorted(set(sys.modules) & set({sorted(MODEL_LIBRARIES)!r}))))")
    loaded = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert json.loads(loaded.stdout) == []


def test_enroll_wait_creates_the_tree_and_enrolls_every_photo_of_the_folder(server, keys, enrolled):
    result, photos = enrolled
    assert result.returncode == 0, result.stderr
    assert f"surface {SURFACE}" in result.stdout and "created" in result.stdout
    assert f"done: {photos} enrolled, 0 failed" in result.stdout
    assert "job " in result.stderr  # the progress bar
    with server.client(keys.enroll) as http:
        tree = http.get("/v1/trees", params={"external_ref": "EL-tree-1"}).json()["trees"][0]
        assert (tree["latitude"], tree["longitude"]) == tuple(map(float, LOCATION))
        detail = http.get(f"/v1/trees/{tree['id']}").json()
    assert [(s["label"], s["image_count"]) for s in detail["surfaces"]] == [(SURFACE, photos)]


def test_enroll_wait_prints_each_failed_photo_with_its_reason_and_exits_4(server, keys, synth_crops, tmp_path):
    folder = tmp_path / "field-photos"
    folder.mkdir()
    good = split(synth_crops, "RP-tree-1_frame-1")[0][0]
    shutil.copy(good, folder / good.name)
    (folder / "broken.jpg").write_bytes(b"this is no photo " * 20)
    result = run_client(server, keys.enroll, "enroll", "oak-7", str(folder), "--wait", "--quiet", "--poll", "0.3")
    assert result.returncode == 4, result.stdout + result.stderr
    assert "surface oak-7_frame-1" in result.stdout  # the tree's next frame: the folder is not <tree>_...
    assert "1 enrolled, 1 failed" in result.stdout
    failed = [line for line in result.stdout.splitlines() if line.strip().startswith("failed ")]
    assert len(failed) == 1 and "broken.jpg: " in failed[0] and len(failed[0].split(": ", 1)[1]) > 3


def test_identify_names_the_enrolled_tree_and_a_far_location_finds_none(server, keys, synth_crops, enrolled):
    assert enrolled[0].returncode == 0, enrolled[0].stderr
    held_out = split(synth_crops, SURFACE)[1][0]
    found = run_client(server, keys.identify, "identify", str(held_out), "--lat", LOCATION[0], "--lon", LOCATION[1])
    assert found.returncode == 0, found.stdout + found.stderr
    assert found.stdout.startswith("EL-tree-1 (tree ") and f"surface {SURFACE}" in found.stdout
    as_json = run_client(server, keys.identify, "identify", str(held_out), "--json", "--top-k", "1")
    answer = json.loads(as_json.stdout)
    assert as_json.returncode == 0 and answer["candidates"][0]["external_ref"] == "EL-tree-1"
    # 10°N 10°E is thousands of km from the tree: it is not searched, so the photo is novel there.
    far = run_client(server, keys.identify, "identify", str(held_out), "--lat", "10", "--lon", "10", "--json")
    assert far.returncode == 4, far.stdout + far.stderr
    assert all(c["external_ref"] != "EL-tree-1" for c in json.loads(far.stdout)["candidates"])


def test_identify_sends_several_photos_of_one_surface_as_one_answer(server, keys, synth_crops, enrolled):
    assert enrolled[0].returncode == 0, enrolled[0].stderr
    held_out = split(synth_crops, SURFACE)[1][:2]
    both = run_client(server, keys.identify, "identify", *map(str, held_out), "--json")
    assert both.returncode == 0, both.stdout + both.stderr
    answer = json.loads(both.stdout)
    assert answer["candidates"][0]["external_ref"] == "EL-tree-1"
    assert len(answer["photos"]) == 2  # the service measured both photos of the one identification


def test_identify_refuses_more_photos_than_the_endpoint_takes_or_a_missing_one(server, keys, synth_crops):
    from indexer.serving.query_photos import MAX_QUERY_PHOTOS

    assert MAX_QUERY_PHOTOS == app_client.MAX_PHOTOS
    photo = split(synth_crops, SURFACE)[1][0]
    too_many = run_client(server, keys.identify, "identify", *[str(photo)] * (MAX_QUERY_PHOTOS + 1))
    assert too_many.returncode == 2 and f"1 to {MAX_QUERY_PHOTOS} photos" in too_many.stderr
    missing = run_client(server, keys.identify, "identify", str(photo), str(photo.with_name("absent.jpg")))
    assert missing.returncode == 2 and "absent.jpg: no such file" in missing.stderr


def test_error_answers_print_the_problem_title_and_detail(server, keys, tmp_path):
    not_a_photo = tmp_path / "bark.jpg"
    not_a_photo.write_bytes(b"plain text, no image")
    bad = run_client(server, keys.identify, "identify", str(not_a_photo))
    assert bad.returncode == 1 and bad.stdout == ""
    assert "400 The photo cannot be read: " in bad.stderr
    unknown_key = run_client(server, "not-a-key", "identify", str(not_a_photo))
    assert unknown_key.returncode == 1 and "401 " in unknown_key.stderr
    weak_key = run_client(server, keys.identify, "enroll", "EL-tree-1", str(tmp_path))
    assert weak_key.returncode == 1 and "403 " in weak_key.stderr
    missing = run_client(server, keys.enroll, "job", "999999")
    assert missing.returncode == 1 and "404 " in missing.stderr and "999999" in missing.stderr


def test_usage_errors_exit_2_before_any_request(server, keys, tmp_path):
    no_key = run_client(server, None, "identify", str(tmp_path / "x.jpg"))
    assert no_key.returncode == 2 and "BARKID_API_KEY" in no_key.stderr
    one_coordinate = run_client(server, keys.identify, "identify", str(tmp_path / "x.jpg"), "--lat", "1")
    assert one_coordinate.returncode == 2 and "--lon" in one_coordinate.stderr
    not_http = run_client(server, keys.identify, "identify", __file__, "--url", "ftp://127.0.0.1/")
    assert not_http.returncode == 2 and "http://" in not_http.stderr
    (tmp_path / "empty").mkdir()
    no_photos = run_client(server, keys.enroll, "enroll", "EL-tree-9", str(tmp_path / "empty"))
    assert no_photos.returncode == 2 and "no photos" in no_photos.stderr
    with server.client(keys.enroll) as http:
        assert http.get("/v1/trees", params={"external_ref": "EL-tree-9"}).json()["total"] == 0


def test_an_unreachable_service_exits_3(keys, tmp_path):
    result = run_client(None, keys.identify, "identify", __file__, "--retries", "1",
                        url=f"http://127.0.0.1:{free_port()}")
    assert result.returncode == 3 and "does not answer" in result.stderr


def test_job_and_jobs_show_the_enrollment(server, keys, enrolled):
    assert enrolled[0].returncode == 0, enrolled[0].stderr
    job_id = int(enrolled[0].stdout.split(": job ", 1)[1].split()[0])
    shown = run_client(server, keys.enroll, "job", str(job_id))
    assert shown.returncode == 0 and shown.stdout.startswith(f"job {job_id} done: ")
    listed = run_client(server, keys.enroll, "jobs", "--all", "--limit", "1")  # one job a page: the cursor is followed
    assert listed.returncode == 0, listed.stderr
    rows = [line.split() for line in listed.stdout.splitlines()[1:]]
    assert [job_id, "done"] in [[int(row[0]), row[1]] for row in rows]
    with server.client(keys.enroll) as http:
        assert len(rows) == len({job["id"] for job in http.get("/v1/enrollments", params={"limit": 100}).json()["jobs"]})


def test_a_retried_write_sends_the_same_idempotency_key(server, keys, synth_crops, tmp_path):
    sent: list[httpx.Request] = []

    def cut_first_post(request: httpx.Request) -> None:
        sent.append(request)
        if request.method == "POST" and sum(r.method == "POST" for r in sent) == 1:
            raise httpx.ConnectError("connection cut before the request left", request=request)

    http = httpx.Client(base_url=server.url, timeout=60, event_hooks={"request": [cut_first_post]})
    with Client(server.url, keys.enroll, retries=2, http=http) as client:
        tree, created = client.find_or_create_tree("LT-tree-9")
        job = client.enroll("LT-tree-9", "LT-tree-9_frame-1", split(synth_crops, "EL-tree-2_frame-1")[0][:2])
    assert created and tree["external_ref"] == "LT-tree-9" and job["total"] == 2
    posts = [(r.url.path, r.headers.get("Idempotency-Key")) for r in sent if r.method == "POST"]
    assert [path for path, _ in posts] == ["/v1/trees", "/v1/trees", "/v1/enrollments"]
    assert posts[0][1] == posts[1][1] != posts[2][1]
    assert all(uuid.UUID(key) for _, key in posts)
    assert all("Idempotency-Key" not in r.headers for r in sent if r.method == "GET")


def test_the_client_retries_until_the_service_is_back(server, keys, synth_crops, enrolled):
    held_out = split(synth_crops, SURFACE)[1][-1]
    server.stop()
    env = {**os.environ, "BARKID_URL": server.url, "BARKID_API_KEY": keys.identify}
    waiting = subprocess.Popen([sys.executable, "-m", "app.cli", "client", "identify", str(held_out),
                                "--retries", "7"], cwd=REPO, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(1.0)
        assert waiting.poll() is None  # still retrying while the service is down
        server.start()
        out, err = waiting.communicate(timeout=180)
    finally:
        if waiting.poll() is None:
            waiting.kill()
    assert waiting.returncode == 0, out + err
    assert out.startswith("EL-tree-1 ")


def test_a_write_whose_answer_is_lost_is_replayed_not_repeated(server, keys, synth_crops):
    """The service commits the job, the answer never arrives; the retry (same key, same body)
    gets the same job back, and no second job exists."""
    answers: list[httpx.Response] = []

    def lose_first_answer(response: httpx.Response) -> None:
        if response.request.method == "POST":
            answers.append(response)
            if len(answers) == 1:
                raise httpx.ReadError("connection lost before the answer was read", request=response.request)

    http = httpx.Client(base_url=server.url, timeout=60, event_hooks={"response": [lose_first_answer]})
    photos = split(synth_crops, "EL-tree-2_frame-1")[0][2:4]
    with Client(server.url, keys.enroll, retries=2, http=http) as client:
        before = {job["id"] for job in client.jobs(None, 100, every_page=True)}
        job = client.enroll("LT-tree-8", "LT-tree-8_frame-1", photos)
        after = {job["id"] for job in client.jobs(None, 100, every_page=True)}
    assert [a.status_code for a in answers] == [202, 202]
    assert answers[1].headers.get("Idempotent-Replayed") == "true"
    assert answers[0].request.headers["Idempotency-Key"] == answers[1].request.headers["Idempotency-Key"]
    assert after - before == {job["id"]}
