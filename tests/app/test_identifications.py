"""Kept identifications over HTTP: the answer under its id, for the key that asked (and admins),
and the query photo beside a candidate's enrolled photo with the verified matches drawn; with a
retention of 0 days no photo is kept."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tests.app.conftest import Server, assert_problem, database_env, files_under, split

LABEL = "EL-tree-1_frame-1"


@pytest.fixture(scope="module")
def identified(server, keys, synth_crops) -> dict:
    """EL-tree-1 enrolled from four photos, and one held-out photo identified with the identify key."""
    enrolled, held_out = split(synth_crops, LABEL)
    with server.client(keys.enroll) as client:
        tree = client.post("/v1/trees", json={"external_ref": "EL-tree-1"}).json()
        files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in enrolled[:4]]
        assert client.post(f"/v1/trees/{tree['id']}/surfaces", files=files, data={"label": LABEL}).status_code == 201
    with server.client(keys.identify) as client:
        answer = client.post("/v1/identify", files={"photo": (held_out[0].name, held_out[0].read_bytes(), "image/jpeg")})
    assert answer.status_code == 200, answer.text
    return answer.json()


def test_an_identification_is_kept_under_its_id_with_its_answer(server, keys, identified):
    assert isinstance(identified["identification_id"], int)
    with server.client(keys.identify) as client:
        kept = client.get(f"/v1/identifications/{identified['identification_id']}")
    assert kept.status_code == 200, kept.text
    body = kept.json()
    assert body["photo_kept"] is True and body["photo_expires_at"] is not None and body["novel"] is False
    assert [(c["image_id"], c["score"]) for c in body["result"]["candidates"]] == \
        [(c["image_id"], c["score"]) for c in identified["candidates"]]
    assert all("matches" not in c for c in body["result"]["candidates"])
    assert body["result"]["candidates"][0]["tree_ref"] == "EL-tree-1"


def test_the_match_drawing_puts_the_query_photo_beside_the_enrolled_one(server, keys, identified):
    best = identified["candidates"][0]
    with server.client(keys.identify) as client:
        png = client.get(f"/v1/identifications/{identified['identification_id']}/matches/{best['image_id']}.png")
        enrolled = client.get(f"/v1/images/{best['image_id']}/photo")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert int(png.headers["X-Barkid-Matches"]) == best["verified_matches"] > 0
    drawing = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_COLOR)
    photo = cv2.imdecode(np.frombuffer(enrolled.content, np.uint8), cv2.IMREAD_COLOR)
    scale = min(1.0, 800 / max(photo.shape[:2]))
    assert drawing.shape[1] > round(photo.shape[1] * scale)  # two photos side by side


def test_another_key_cannot_read_an_identification_but_an_admin_can(server, keys, identified):
    path = f"/v1/identifications/{identified['identification_id']}"
    with server.client(keys.enroll) as client:
        assert_problem(client.get(path), 404, type="not-found")
        assert_problem(client.get(path + f"/matches/{identified['candidates'][0]['image_id']}.png"), 404)
    with server.client(keys.admin) as client:
        assert client.get(path).status_code == 200


def test_a_drawing_for_an_image_that_is_no_candidate_is_404(server, keys, identified):
    with server.client(keys.identify) as client:
        unknown = client.get(f"/v1/identifications/{identified['identification_id']}/matches/999999.png")
        assert_problem(unknown, 404, type="not-found")
        assert_problem(client.get("/v1/identifications/999999"), 404, type="not-found")
        assert_problem(client.get("/v1/identifications/0"), 422, type="validation-error")


def test_a_retention_of_zero_days_keeps_no_query_photo(server, prepared, keys, synth_crops, service_database_url,
                                                        identified):
    module_server = server
    module_server.stop()  # one server per data dir
    server = Server(prepared.data_dir, extra_env={**database_env(service_database_url),
                                                  "BARKID_IDENTIFICATION_RETENTION_DAYS": "0"}).start()
    try:
        before = files_under(prepared.data_dir / "identifications")
        photo = split(synth_crops, LABEL)[1][1]
        with server.client(keys.identify) as client:
            answer = client.post("/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")})
            assert answer.status_code == 200, answer.text
            kept = client.get(f"/v1/identifications/{answer.json()['identification_id']}").json()
            drawing = client.get(f"/v1/identifications/{kept['id']}/matches/"
                                 f"{answer.json()['candidates'][0]['image_id']}.png")
        assert kept["photo_kept"] is False and kept["photo_expires_at"] is None
        assert_problem(drawing, 409, "not kept", type="missing-signature")
        assert files_under(prepared.data_dir / "identifications") == before
    finally:
        server.stop()
        module_server.start()
