"""POST /v1/identify with several photos of one surface, and the photos it refuses before any
search with the advice to retake them: a real `barkid serve` (uvicorn) on a SQLite file, the
descriptor `auto` serves, photos of `synth_small`."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from indexer.core.imageio import decode_image, encode_jpeg
from tests.app.conftest import ENROLLED, NEVER_ENROLLED, assert_problem, photos_of, query_rows, split


@pytest.fixture(scope="module")
def enrolled(server, keys, synth_crops) -> dict[str, dict]:
    """Each ENROLLED surface enrolled through the API; label -> {"ref", "surface_id", "held_out"}."""
    out = {}
    with server.client(keys.enroll) as client:
        for label in ENROLLED:
            ref = label.split("_")[0]
            tree = client.post("/v1/trees", json={"external_ref": ref})
            assert tree.status_code == 201, tree.text
            photos, held_out = split(synth_crops, label)
            files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
            surface = client.post(f"/v1/trees/{tree.json()['id']}/surfaces", files=files, data={"label": label})
            assert surface.status_code == 201, surface.text
            out[label] = {"ref": ref, "surface_id": surface.json()["id"], "held_out": held_out}
    return out


RETAKE_TYPES = ("photo-blurred", "photo-too-dark", "photo-too-bright", "photo-too-few-keypoints",
                "photo-too-little-bark")


def identify(client, *photos: tuple[str, bytes], **form):
    return client.post("/v1/identify", files=[("photo", (name, data, "image/jpeg")) for name, data in photos],
                       data=form)


def as_upload(path: Path) -> tuple[str, bytes]:
    return path.name, path.read_bytes()


def logged(server) -> int:
    return query_rows(server.database, "SELECT count(*) FROM identification_log")[0][0]


def test_two_photos_of_a_surface_give_one_answer_scoring_at_least_each_photo_alone(server, keys, enrolled):
    entry = enrolled[ENROLLED[0]]
    first, second = (as_upload(p) for p in entry["held_out"])
    with server.client(keys.identify) as client:
        alone = [identify(client, photo).json() for photo in (first, second)]
        both = identify(client, first, second)
    assert both.status_code == 200, both.text
    body = both.json()
    best = body["candidates"][0]
    assert best["external_ref"] == entry["ref"] and not body["novel"]
    assert best["surface_id"] == entry["surface_id"]
    assert len(body["photos"]) == 2 and body["query"]["keypoints"] == body["photos"][0]["keypoints"]
    assert best["query_photo"] in (0, 1)
    # one score scale: the best two (query photo, enrolled photo) pairs of the surface
    assert best["score"] >= max(a["candidates"][0]["score"] for a in alone)
    assert body["threshold"] == alone[0]["threshold"]
    assert body["searched"] >= max(a["searched"] for a in alone)


def test_two_photos_of_a_never_enrolled_surface_are_novel(server, keys, enrolled, synth_crops):
    photos = [as_upload(p) for p in photos_of(synth_crops, NEVER_ENROLLED[0])[:2]]
    with server.client(keys.identify) as client:
        body = identify(client, *photos).json()
    assert body["novel"] is True
    assert all(c["score"] < body["threshold"] for c in body["candidates"])


def test_matches_of_a_candidate_lie_in_the_photo_it_names(server, keys, enrolled):
    entry = enrolled[ENROLLED[1]]
    photo = entry["held_out"][0]
    small = decode_image(photo.read_bytes())
    small = cv2.resize(small, None, fx=0.8, fy=0.8, interpolation=cv2.INTER_AREA)
    with server.client(keys.identify) as client:
        body = identify(client, ("small.jpg", encode_jpeg(small, 92)), as_upload(photo)).json()
    for candidate in body["candidates"]:
        size = body["photos"][candidate["query_photo"]]
        for match in candidate["matches"]:
            assert 0 <= match["query"][0] < size["width"] and 0 <= match["query"][1] < size["height"]


def test_more_than_five_photos_are_refused_and_nothing_is_logged(server, keys, enrolled, synth_crops):
    photos = [as_upload(p) for p in photos_of(synth_crops, ENROLLED[2])[:6]]
    before = logged(server)
    with server.client(keys.identify) as client:
        problem = assert_problem(identify(client, *photos), 422, type="validation-error")
        schema = client.get("/openapi.json").json()
    assert problem["errors"][0]["loc"] == ["body", "photo"] and "at most 5" in problem["errors"][0]["msg"]
    assert logged(server) == before
    body = schema["paths"]["/v1/identify"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    if "$ref" in body:
        body = schema["components"]["schemas"][body["$ref"].rsplit("/", 1)[1]]
    assert body["properties"]["photo"]["maxItems"] == 5


def test_the_same_photo_twice_is_refused(server, keys, enrolled):
    photo = as_upload(enrolled[ENROLLED[0]]["held_out"][0])
    with server.client(keys.identify) as client:
        assert_problem(identify(client, photo, ("again.jpg", photo[1])), 400, "same photo", type="repeated-photo")


def retake_problem(server, keys, *photos: tuple[str, bytes], kind: str) -> dict:
    """The problem answer to photos the service refuses before searching: 400 of type `kind`, with
    the advice to retake it, and no identification logged."""
    before = logged(server)
    with server.client(keys.identify) as client:
        problem = assert_problem(identify(client, *photos), 400, type=kind)
    assert "again" in problem["advice"] and problem["limit"] is not None and problem["measured"] is not None
    assert logged(server) == before
    return problem


def test_a_photo_blurred_past_identifying_is_refused_with_the_advice_to_retake(server, keys, enrolled):
    image = decode_image(enrolled[ENROLLED[0]]["held_out"][0].read_bytes())
    blurred = encode_jpeg(cv2.GaussianBlur(image, (0, 0), 12.0), 92)
    before = logged(server)
    with server.client(keys.identify) as client:
        problem = assert_problem(identify(client, ("blurred.jpg", blurred)), 400)
    # blur this strong leaves too little texture anywhere: refused as blurred, as showing too little
    # bark or too few keypoints, whichever limit it misses first
    assert problem["type"].rsplit("/", 1)[1] in RETAKE_TYPES, problem
    assert problem["measured"] < problem["limit"] and "again" in problem["advice"]
    assert problem["photo"] == 0 and "blurred.jpg" in problem["detail"]
    assert logged(server) == before


def test_a_dark_photo_is_refused_with_the_advice_to_find_light(server, keys, enrolled):
    image = decode_image(enrolled[ENROLLED[1]]["held_out"][0].read_bytes())
    dark = encode_jpeg((image.astype(np.float32) * 0.02).astype(np.uint8), 92)
    problem = retake_problem(server, keys, ("dark.jpg", dark), kind="photo-too-dark")
    assert "light" in problem["advice"]


def test_a_washed_out_photo_is_refused_as_too_bright(server, keys, enrolled):
    image = decode_image(enrolled[ENROLLED[1]]["held_out"][0].read_bytes())
    bright = encode_jpeg(np.clip(image.astype(np.float32) * 20 + 200, 0, 255).astype(np.uint8), 92)
    retake_problem(server, keys, ("bright.jpg", bright), kind="photo-too-bright")


def test_a_photo_mostly_of_something_else_is_refused_as_too_little_bark(server, keys, enrolled):
    image = decode_image(enrolled[ENROLLED[2]]["held_out"][0].read_bytes())
    wall = np.full_like(image, 120)
    h, w = image.shape[:2]
    wall[: h // 2, : w // 4] = image[: h // 2, : w // 4]  # an eighth of the photo is bark
    problem = retake_problem(server, keys, ("wall.jpg", encode_jpeg(wall, 92)), kind="photo-too-little-bark")
    assert problem["measured"] < problem["limit"]


def test_one_unusable_photo_among_two_refuses_the_request_naming_it(server, keys, enrolled):
    good = enrolled[ENROLLED[0]]["held_out"][0]
    image = decode_image(good.read_bytes())
    blurred = encode_jpeg(cv2.GaussianBlur(image, (0, 0), 12.0), 92)
    before = logged(server)
    with server.client(keys.identify) as client:
        problem = assert_problem(identify(client, as_upload(good), ("second.jpg", blurred)), 400)
    assert problem["type"].rsplit("/", 1)[1] in RETAKE_TYPES, problem
    assert problem["photo"] == 1 and "second.jpg" in problem["detail"] and "again" in problem["advice"]
    assert logged(server) == before
