"""End-to-end tests of the HTTP service: one real `barkid serve` (uvicorn) for the module, a real
database — the module runs twice, on a SQLite file and on a PostgreSQL database (`-k postgres`) —
and the real descriptor backend (the one `auto` serves: `models/weights/selection.json`)."""

from __future__ import annotations

import io
import select
import socket
import time
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from indexer.serving.defaults import GV_ALPHA, GV_RHO, QUERY_MAX_SIDE
from tests.app.conftest import (
    DATABASE_ENGINES,
    ENROLLED,
    NEVER_ENROLLED,
    assert_problem,
    database_snapshot,
    files_under,
    photos_of,
    query_rows,
    split,
)

pytestmark = pytest.mark.parametrize("database_engine", DATABASE_ENGINES, indirect=True, scope="module")

BULK_SURFACE = "EL-tree-2_frame-2"  # enrolled through a bulk zip
LOCATED_TREE = ("EL-tree-1", 46.80, -71.22)  # the one tree with a location


@pytest.fixture(scope="module")
def enrolled(server, keys, synth_crops) -> dict[str, dict]:
    """Each ENROLLED surface enrolled through the API: tree created, then its surface with photos.
    Returns surface label -> {"tree": tree json, "surface": surface json, "held_out": [paths]}."""
    out = {}
    with server.client(keys.enroll) as client:
        for label in ENROLLED:
            ref = label.split("_")[0]
            body = {"external_ref": ref, "species": "elm" if ref.startswith("EL") else "red pine"}
            if ref == LOCATED_TREE[0]:
                body.update(latitude=LOCATED_TREE[1], longitude=LOCATED_TREE[2])
            tree = client.post("/v1/trees", json=body)
            assert tree.status_code == 201, tree.text
            photos, held_out = split(synth_crops, label)
            files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
            started = time.perf_counter()
            surface = client.post(f"/v1/trees/{tree.json()['id']}/surfaces", files=files, data={"label": label})
            print(f"enrolled {len(photos)} photos of {label} in {time.perf_counter() - started:.2f} s")
            assert surface.status_code == 201, surface.text
            assert len(surface.json()["images"]) == len(photos)
            out[label] = {"tree": tree.json(), "surface": surface.json(), "held_out": held_out}
    return out


def identify(client, photo: Path, **form):
    return client.post("/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")}, data=form)


# ------------------------------------------------------------------------------------ identify


def test_held_out_photos_are_identified_as_their_tree_at_rank_1(server, keys, enrolled):
    with server.client(keys.identify) as client:
        for label, entry in enrolled.items():
            for photo in entry["held_out"]:
                answer = identify(client, photo, top_k=3)
                assert answer.status_code == 200, answer.text
                body = answer.json()
                best = body["candidates"][0]
                print(photo.name, "->", best["external_ref"], best["score"], body["timings_ms"])
                assert best["external_ref"] == entry["tree"]["external_ref"]
                assert best["surface_id"] == entry["surface"]["id"]
                assert best["verified_matches"] == len(best["matches"]) > 0
                # the photo scores the matches the similarity check keeps (of both descriptors for a
                # fusion), and those are the ones drawn; its surface the mean of its best two photos
                assert best["image_score"] == len(best["matches"])
                assert best["score"] <= best["image_score"]
                assert set(body["timings_ms"]) == {"signature", "prefilter", "rerank", "total"}
                assert body["threshold_source"] in {"setting", "calibrated", "default"}


def test_photo_of_a_never_enrolled_surface_is_novel(server, keys, enrolled, synth_crops):
    with server.client(keys.identify) as client:
        for label in NEVER_ENROLLED:
            for photo in photos_of(synth_crops, label)[:2]:
                body = identify(client, photo).json()
                scores = [c["score"] for c in body["candidates"]]
                print(photo.name, "novel" if body["novel"] else "KNOWN", scores, "threshold", body["threshold"])
                assert body["novel"] is True
                assert all(s < body["threshold"] for s in scores)


def test_every_identification_is_logged_with_its_key(server, keys, enrolled):
    photo = enrolled[ENROLLED[0]]["held_out"][0]
    before = database_snapshot(server.database)["identification_log"]
    with server.client(keys.identify) as client:
        assert identify(client, photo).status_code == 200
    [(count, key_id)] = query_rows(server.database, "SELECT count(*), max(key_id) FROM identification_log")
    [(label,)] = query_rows(server.database, "SELECT label FROM api_keys WHERE id = :id", id=key_id)
    assert count == before + 1
    assert label == "test identify"


def test_location_excludes_trees_beyond_the_radius_inside_the_search(server, keys, enrolled):
    ref, lat, lon = LOCATED_TREE
    label = next(k for k in enrolled if k.startswith(ref))
    photo = enrolled[label]["held_out"][0]
    with server.client(keys.identify) as client:
        near = identify(client, photo, lat=lat + 0.001, lon=lon).json()
        far = identify(client, photo, lat=lat + 1.0, lon=lon).json()  # ~111 km north
    assert near["candidates"][0]["external_ref"] == ref
    assert ref not in [c["external_ref"] for c in far["candidates"]]
    # Trees without a location stay admissible: every image but the located tree's.
    assert far["admissible_images"] == near["admissible_images"] - enrolled[label]["surface"]["image_count"]


# ------------------------------------------------------------------------------------ catalogue


def test_photos_added_to_a_surface_are_listed_and_an_admin_can_delete_one(server, keys, enrolled):
    entry = enrolled[ENROLLED[1]]
    surface_id = entry["surface"]["id"]
    photo = entry["held_out"][1]
    with server.client(keys.enroll) as client:
        added = client.post(f"/v1/surfaces/{surface_id}/images",
                            files=[("photos", (photo.name, photo.read_bytes(), "image/jpeg"))])
        assert added.status_code == 201, added.text
        image_id = added.json()["images"][0]["id"]
        again = client.post(f"/v1/surfaces/{surface_id}/images",
                            files=[("photos", (photo.name, photo.read_bytes(), "image/jpeg"))])
        duplicate = assert_problem(again, 409, "already enrolled", type="duplicate-image")
        assert (duplicate["existing_image_id"], duplicate["surface_id"]) == (image_id, surface_id)
        surface = client.get(f"/v1/surfaces/{surface_id}").json()
        assert image_id in [i["id"] for i in surface["images"]]
        tree = client.get(f"/v1/trees/{entry['tree']['id']}").json()
        assert tree["image_count"] == surface["image_count"] == entry["surface"]["image_count"] + 1
        assert client.delete(f"/v1/images/{image_id}").status_code == 403  # enroll is not admin
    with server.client(keys.admin) as admin:
        deleted = admin.delete(f"/v1/images/{image_id}")
        assert deleted.status_code == 200 and deleted.json()["images_removed"] == 1
        assert admin.get(f"/v1/images/{image_id}").status_code == 404
        assert admin.get("/readyz").json()["ready"] is True


def test_tree_list_and_detail_show_counts(server, keys, enrolled):
    with server.client(keys.identify) as client:
        listing = client.get("/v1/trees").json()
        one = client.get("/v1/trees", params={"external_ref": "RP-tree-1"}).json()
    refs = {t["external_ref"] for t in listing["trees"]}
    assert {label.split("_")[0] for label in ENROLLED} <= refs
    assert one["total"] == 1 and one["trees"][0]["surface_count"] == 1


def test_matches_between_two_enrolled_photos_are_drawn_as_png(server, keys, enrolled):
    images = enrolled[ENROLLED[2]]["surface"]["images"]
    with server.client(keys.identify) as client:
        answer = client.get(f"/v1/images/{images[0]['id']}/matches", params={"against": images[1]["id"]})
    assert answer.status_code == 200
    assert answer.headers["content-type"] == "image/png"
    png = cv2.imdecode(np.frombuffer(answer.content, np.uint8), cv2.IMREAD_COLOR)
    assert png is not None and png.shape[1] > png.shape[0]  # side by side
    assert int(answer.headers["x-barkid-matches"]) > 0


# ------------------------------------------------------------------------------------ bulk


def test_bulk_zip_enrollment_reports_progress_and_per_file_errors(server, keys, enrolled, synth_crops):
    photos, held_out = split(synth_crops, BULK_SURFACE)
    archive = io.BytesIO()
    with zipfile.ZipFile(archive, "w") as z:
        for p in photos:
            z.write(p, f"{BULK_SURFACE}/{p.name}")
        z.writestr(f"{BULK_SURFACE}/broken.jpg", photos[0].read_bytes()[:5000])  # truncated
    with server.client(keys.enroll) as client:
        accepted = client.post("/v1/enrollments",
                               files={"archive": ("bulk.zip", archive.getvalue(), "application/zip")})
        assert accepted.status_code == 202, accepted.text
        job_id = accepted.json()["id"]
        assert accepted.headers["location"] == f"/v1/enrollments/{job_id}"
        deadline = time.monotonic() + 120
        while (job := client.get(f"/v1/enrollments/{job_id}").json())["status"] in ("queued", "running"):
            assert time.monotonic() < deadline, job
            time.sleep(0.2)
    assert job["status"] == "done", job
    assert (job["total"], job["done"], job["failed"]) == (len(photos) + 1, len(photos), 1)
    broken = next(i for i in job["items"] if i["file_name"].endswith("broken.jpg"))
    assert broken["status"] == "failed" and "truncated" in broken["error"]
    with server.client(keys.identify) as client:
        best = identify(client, held_out[0]).json()["candidates"][0]
    assert best["surface_label"] == BULK_SURFACE and best["external_ref"] == "EL-tree-2"
    # Staged files are removed once enrolled; the failed photo's is kept for a retry.
    left = files_under(server.data_dir / "uploads")
    assert len(left) == 1 and next(iter(left)).endswith("broken.jpg"), left


# ------------------------------------------------------------------------------------ security, bad input


@pytest.fixture()
def unchanged(server):
    """Asserts, after the test, that no table row and no stored file was added or removed."""
    before = database_snapshot(server.database), files_under(server.data_dir / "images"), \
        files_under(server.data_dir / "uploads")
    yield
    after = database_snapshot(server.database), files_under(server.data_dir / "images"), \
        files_under(server.data_dir / "uploads")
    assert after == before


def _error(answer, status: int, *words: str, type: str | None = None) -> dict:
    return assert_problem(answer, status, *words, type=type)


def test_keys_are_checked_before_anything_is_written(server, keys, enrolled, unchanged):
    tree = {"external_ref": "intruder"}
    with server.client() as anonymous:
        _error(anonymous.post("/v1/trees", json=tree), 401, "missing API key", type="unauthorized")
        _error(anonymous.get("/v1/trees"), 401)
    with server.client("bk_not-a-real-key") as stranger:
        _error(stranger.post("/v1/trees", json=tree), 401, "unknown")
    with server.client(keys.identify) as field_app:
        _error(field_app.post("/v1/trees", json=tree), 403, "enroll", type="forbidden")
        _error(field_app.post("/v1/enrollments", files={"photos": ("a.jpg", b"x", "image/jpeg")}), 403)
    with server.client(keys.enroll) as operator:
        _error(operator.delete(f"/v1/trees/{enrolled[ENROLLED[0]]['tree']['id']}"), 403, "admin")


def _big_png(pixels: int) -> bytes:
    side = int(np.ceil(np.sqrt(pixels)))
    ok, png = cv2.imencode(".png", np.zeros((side, side), np.uint8))
    return png.tobytes()


def _raw_request(port: int, head: str, chunks, read_timeout: float = 20.0) -> tuple[int, float, int]:
    """Send a request by hand, like a client that watches for an early answer while it uploads;
    returns (status, seconds until the answer, body bytes sent)."""
    sent = 0
    started = time.perf_counter()
    response = b""
    with socket.create_connection(("127.0.0.1", port), timeout=read_timeout) as sock:
        sock.sendall(head.encode())
        try:
            for chunk in chunks:
                if select.select([sock], [], [], 0)[0]:
                    break  # the server answered before the body was complete
                sock.sendall(chunk)
                sent += len(chunk)
        except (BrokenPipeError, ConnectionResetError):
            pass
        try:
            while b"\r\n" not in response:
                data = sock.recv(4096)
                if not data:
                    break
                response += data
        except ConnectionResetError:
            pass
    assert response, f"no answer after {sent} bytes sent"
    return int(response.split(b" ", 2)[1]), time.perf_counter() - started, sent


def test_oversized_upload_is_refused_by_content_length_without_reading_it(server, keys, unchanged):
    head = (f"POST /v1/identify HTTP/1.1\r\nHost: x\r\nX-API-Key: {keys.identify}\r\n"
            "Content-Type: multipart/form-data; boundary=b\r\nContent-Length: 1000000000\r\n\r\n")
    status, seconds, _ = _raw_request(server.port, head, [b"--b\r\n"])
    assert status == 413 and seconds < 5  # a 1 GB body announced, 5 bytes sent


def test_oversized_chunked_upload_is_cut_off_while_streaming(server, keys, unchanged):
    head = (f"POST /v1/identify HTTP/1.1\r\nHost: x\r\nX-API-Key: {keys.identify}\r\n"
            "Content-Type: multipart/form-data; boundary=b\r\nTransfer-Encoding: chunked\r\n\r\n")
    part = b'--b\r\nContent-Disposition: form-data; name="photo"; filename="p.jpg"\r\n\r\n'
    block = b"0" * (1024 * 1024)
    bodies = [part] + [block] * 200  # a photo part that never ends: up to 200 MB
    chunks = (f"{len(b):x}\r\n".encode() + b + b"\r\n" for b in bodies)
    status, _, sent = _raw_request(server.port, head, chunks)
    assert status == 413
    assert sent < 120 * 1024 * 1024  # stopped long before the 200 MB were sent


@pytest.mark.parametrize("case", ["non-image", "truncated", "empty", "too many pixels", "over 20 MB"])
def test_bad_photos_are_refused_with_a_clear_message(server, keys, enrolled, case, unchanged):
    good = enrolled[ENROLLED[0]]["held_out"][0].read_bytes()
    data, status, words, kind = {
        "non-image": (b"%PDF-1.4 not a photo", 400, ("not an image",), "bad-photo"),
        "truncated": (good[: len(good) // 2], 400, ("truncated",), "bad-photo"),
        "empty": (b"", 400, ("empty",), "bad-photo"),
        "too many pixels": (_big_png(40_000_001), 413, ("too many pixels",), "photo-too-many-pixels"),
        "over 20 MB": (good + b"\0" * (20 * 1024 * 1024), 413, ("larger than",), "photo-too-large"),
    }[case]
    tree_id = enrolled[ENROLLED[0]]["tree"]["id"]
    surface_id = enrolled[ENROLLED[0]]["surface"]["id"]
    with server.client(keys.admin) as client:
        answers = [client.post("/v1/identify", files={"photo": ("p.jpg", data, "image/jpeg")})]
        # One good and one bad photo: neither is enrolled, no surface is created.
        files = [("photos", ("good.jpg", good, "image/jpeg")), ("photos", ("bad.jpg", data, "image/jpeg"))]
        answers.append(client.post(f"/v1/trees/{tree_id}/surfaces", files=files, data={"label": "new"}))
        answers.append(client.post(f"/v1/surfaces/{surface_id}/images", files=files))
    for answer in answers:
        problem = _error(answer, status, *words, type=kind)
        if kind == "photo-too-many-pixels":
            assert problem["max_pixels"] == 40_000_000
        if kind == "photo-too-large":
            assert problem["max_bytes"] == 20 * 1024 * 1024


def test_unknown_ids_are_404_and_write_nothing(server, keys, enrolled, unchanged):
    photo = enrolled[ENROLLED[0]]["held_out"][0]
    files = [("photos", (photo.name, photo.read_bytes(), "image/jpeg"))]
    with server.client(keys.admin) as client:
        _error(client.post("/v1/trees/999999/surfaces", files=files), 404, "tree 999999")
        _error(client.post("/v1/surfaces/999999/images", files=files), 404, "surface 999999")
        _error(client.post("/v1/enrollments", files=files, data={"surface_id": "999999"}), 404, "surface")
        for path in ("/v1/trees/999999", "/v1/surfaces/999999", "/v1/images/999999", "/v1/enrollments/999999"):
            _error(client.get(path), 404)
        for path in ("/v1/trees/999999", "/v1/surfaces/999999", "/v1/images/999999"):
            _error(client.delete(path), 404)
        _error(client.post("/v1/trees", json={"external_ref": enrolled[ENROLLED[0]]["tree"]["external_ref"]}), 409,
               "already exists", type="already-exists")
        _error(client.post("/v1/trees", json={"external_ref": "x", "latitude": 10.0}), 422, "latitude and longitude",
               type="validation-error")
        _error(client.post("/v1/identify", files={"photo": ("p.jpg", photo.read_bytes())}, data={"top_k": "0"}), 422,
               type="validation-error")


@pytest.mark.parametrize("case", ["path traversal", "not a zip", "wrong layout", "link"])
def test_unsafe_or_malformed_zips_are_refused(server, keys, enrolled, case, unchanged):
    good = enrolled[ENROLLED[0]]["held_out"][0].read_bytes()
    buffer = io.BytesIO()
    if case == "not a zip":
        buffer.write(b"PK\x03\x04 this is not really a zip")
    else:
        with zipfile.ZipFile(buffer, "w") as z:
            if case == "path traversal":
                z.writestr("EL-tree-9_frame-1/ok.jpg", good)
                z.writestr("../../evil.jpg", good)
            elif case == "wrong layout":
                z.writestr("a/b/c/deep.jpg", good)
            else:
                info = zipfile.ZipInfo("EL-tree-9_frame-1/link.jpg")
                info.external_attr = (0o120777 << 16)
                z.writestr(info, "/etc/passwd")
    with server.client(keys.enroll) as client:
        answer = client.post("/v1/enrollments", files={"archive": ("x.zip", buffer.getvalue(), "application/zip")})
    _error(answer, 400, type="bad-archive")
    assert not (server.data_dir.parent / "evil.jpg").exists()


# ------------------------------------------------------------------------------------ operations


def test_health_readiness_metrics_and_docs(server, keys, enrolled):
    with server.client() as client:
        assert client.get("/healthz").json() == {"status": "ok"}
        ready = client.get("/readyz")
        assert ready.status_code == 200 and ready.json()["ready"] is True, ready.text
        assert all(ready.json()["checks"].values())
        status = ready.json()["status"]  # the GV the scores and the threshold are made with
        assert (status["gv_alpha"], status["gv_rho"]) == (GV_ALPHA, GV_RHO)
        assert status["query_max_side"] == QUERY_MAX_SIDE  # the working size queries are detected at
        metrics = client.get("/metrics").text
        assert 'barkid_identify_stage_seconds_count{stage="rerank"}' in metrics
        assert 'barkid_enrolled_images_total{source="api"}' in metrics
        assert 'barkid_http_errors_total{status="401"}' in metrics and '{status="413"}' in metrics
        spec = client.get("/openapi.json").json()
        assert "Identify the tree" in spec["paths"]["/v1/identify"]["post"]["description"]
        assert client.get("/docs").status_code == 200
