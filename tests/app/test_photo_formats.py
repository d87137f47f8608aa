"""Photo formats through the real service: JPEG, PNG, WebP and HEIC are identified and enrolled;
other images get 415; a large JPEG is decoded reduced to the working size and still answered in
the photo's own pixels."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pillow_heif
import pytest
from PIL import Image

from indexer.core.imageio import encode_jpeg, read_image
from tests.app.conftest import assert_problem, split

LABEL = "EL-tree-1_frame-1"


def encoded(image: np.ndarray, kind: str) -> bytes:
    """BGR (H, W, 3) u8 -> bytes of `kind` ("PNG", "WEBP", "HEIF", "TIFF", "BMP") written by Pillow."""
    pillow_heif.register_heif_opener()
    buffer = io.BytesIO()
    options = {"quality": 92} if kind in ("WEBP", "HEIF") else {}
    Image.fromarray(np.ascontiguousarray(image[..., ::-1])).save(buffer, kind, **options)
    return buffer.getvalue()


@pytest.fixture(scope="module")
def surface(server, keys, synth_crops) -> dict:
    photos, held_out = split(synth_crops, LABEL)
    with server.client(keys.enroll) as client:
        tree = client.post("/v1/trees", json={"external_ref": "EL-tree-1"})
        assert tree.status_code == 201, tree.text
        files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
        answer = client.post(f"/v1/trees/{tree.json()['id']}/surfaces", files=files, data={"label": LABEL})
        assert answer.status_code == 201, answer.text
    return {"tree": tree.json(), "surface": answer.json(), "held_out": held_out}


@pytest.mark.parametrize("kind", ["PNG", "WEBP", "HEIF"])
def test_png_webp_and_heic_photos_are_identified_like_the_jpeg(server, keys, surface, kind):
    photo = surface["held_out"][0]
    image = read_image(photo)
    with server.client(keys.identify) as client:
        jpeg = client.post("/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")})
        other = client.post("/v1/identify", files={"photo": (f"p.{kind.lower()}", encoded(image, kind), "image/x")})
    assert jpeg.status_code == other.status_code == 200, other.text
    assert other.json()["candidates"][0]["external_ref"] == jpeg.json()["candidates"][0]["external_ref"] == "EL-tree-1"
    assert (other.json()["query"]["width"], other.json()["query"]["height"]) == (image.shape[1], image.shape[0])


@pytest.mark.parametrize("kind", ["TIFF", "BMP"])
def test_tiff_and_bmp_photos_are_refused_with_415_and_write_nothing(server, keys, surface, kind):
    image = read_image(surface["held_out"][0])
    with server.client(keys.enroll) as client:
        before = client.get(f"/v1/surfaces/{surface['surface']['id']}").json()
        identify = client.post("/v1/identify", files={"photo": ("p.img", encoded(image, kind), "image/x")})
        enroll = client.post(f"/v1/surfaces/{surface['surface']['id']}/images",
                             files=[("photos", ("p.img", encoded(image, kind), "image/x"))])
        after = client.get(f"/v1/surfaces/{surface['surface']['id']}").json()
    for answer in (identify, enroll):
        problem = assert_problem(answer, 415, kind, "HEIC")
        assert "WebP" in problem["detail"]
    assert after == before


def test_a_large_jpeg_is_answered_in_its_own_pixels(server, keys, surface):
    image = read_image(surface["held_out"][1])
    large = cv2.resize(image, (image.shape[1] * 4, image.shape[0] * 4), interpolation=cv2.INTER_CUBIC)
    with server.client(keys.identify) as client:
        answer = client.post("/v1/identify", files={"photo": ("large.jpg", encode_jpeg(large), "image/jpeg")})
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert (body["query"]["width"], body["query"]["height"]) == (large.shape[1], large.shape[0])
    assert body["candidates"][0]["external_ref"] == "EL-tree-1" and not body["novel"]


def test_a_heic_photo_is_enrolled_and_stored_as_sent(server, keys, surface):
    image = read_image(surface["held_out"][1])
    data = encoded(image, "HEIF")
    with server.client(keys.enroll) as client:
        answer = client.post(f"/v1/surfaces/{surface['surface']['id']}/images",
                             files=[("photos", ("phone.heic", data, "image/heic"))])
    assert answer.status_code == 201, answer.text
    stored = answer.json()["images"][0]
    assert (stored["width"], stored["height"]) == (image.shape[1], image.shape[0])
    assert stored["bytes"] == len(data) and stored["file_name"] == "phone.heic"
