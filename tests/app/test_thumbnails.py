"""A photo's thumbnail from the real service: a JPEG whose long side is at most `max_side`,
cacheable by the photo's hash, a 422 problem for a size out of range; any key may read it."""

from __future__ import annotations

import httpx
import pytest

from app.keys_cli import create_key
from app.settings import Settings
from indexer.core.imageio import decode_image
from tests.app.conftest import assert_problem, photos_of


def enroll_photo(client: httpx.Client, photo) -> dict:
    tree = client.post("/v1/trees", json={"external_ref": f"thumb-{photo.stem}"})
    assert tree.status_code == 201, tree.text
    surface = client.post(f"/v1/trees/{tree.json()['id']}/surfaces",
                          files=[("photos", (photo.name, photo.read_bytes(), "image/jpeg"))])
    assert surface.status_code == 201, surface.text
    return surface.json()["images"][0]


@pytest.fixture(scope="module")
def lookup_key(prepared) -> str:
    """A key of the read-only lookup role, in the module's SQLite database."""
    return create_key(Settings(data_dir=prepared.data_dir), "lookup", "thumbnails")


@pytest.fixture(scope="module")
def enrolled(server, keys, synth_crops) -> tuple[dict, bytes]:
    photo = photos_of(synth_crops, "RP-tree-1_frame-1")[0]
    with server.client(keys.enroll) as client:
        return enroll_photo(client, photo), photo.read_bytes()


@pytest.mark.parametrize("max_side", [32, 100, 256])
def test_a_thumbnail_is_a_jpeg_whose_long_side_is_at_most_max_side(server, lookup_key, enrolled, max_side):
    image, original = enrolled
    with server.client(lookup_key) as client:
        answer = client.get(f"/v1/images/{image['id']}/photo", params={"max_side": max_side})
    assert answer.status_code == 200, answer.text
    assert answer.headers["content-type"] == "image/jpeg"
    pixels = decode_image(answer.content)
    full = decode_image(original)
    assert max(pixels.shape[:2]) == min(max_side, max(full.shape[:2]))
    # The aspect ratio is kept (to a pixel's rounding).
    assert abs(pixels.shape[1] / pixels.shape[0] - full.shape[1] / full.shape[0]) < 2 / min(pixels.shape[:2])
    assert len(answer.content) < len(original) or max_side >= max(full.shape[:2])


def test_a_thumbnail_carries_an_etag_from_the_photos_hash_and_answers_304_to_it(server, lookup_key, enrolled):
    image, original = enrolled
    with server.client(lookup_key) as client:
        first = client.get(f"/v1/images/{image['id']}/photo", params={"max_side": 64})
        again = client.get(f"/v1/images/{image['id']}/photo", params={"max_side": 64},
                           headers={"If-None-Match": first.headers["ETag"]})
        full = client.get(f"/v1/images/{image['id']}/photo")
    assert image["sha256"] in first.headers["ETag"] and first.headers["ETag"] != full.headers["ETag"]
    assert first.headers["Cache-Control"].startswith("private, max-age=")
    assert int(first.headers["Cache-Control"].split("max-age=")[1]) > 0
    assert again.status_code == 304 and again.content == b""
    assert full.status_code == 200 and full.content == original and image["sha256"] in full.headers["ETag"]


@pytest.mark.parametrize("max_side", ["0", "31", "2049", "-5", "big", "1e3"])
def test_a_max_side_out_of_range_is_a_422_problem(server, lookup_key, enrolled, max_side):
    image, _ = enrolled
    with server.client(lookup_key) as client:
        answer = client.get(f"/v1/images/{image['id']}/photo", params={"max_side": max_side})
    assert_problem(answer, 422, "max_side", type="validation-error")


def test_a_thumbnail_of_an_unknown_image_is_404_and_needs_a_key(server, lookup_key):
    with server.client(lookup_key) as client:
        missing = client.get("/v1/images/999999999/photo", params={"max_side": 64})
    with httpx.Client(base_url=server.url) as anonymous:
        unauthorised = anonymous.get("/v1/images/1/photo", params={"max_side": 64})
    assert_problem(missing, 404, type="not-found")
    assert unauthorised.status_code == 401
