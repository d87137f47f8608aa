"""A photo decoded grey (`decode_image(..., grey=True)`, what the service keeps of an upload while
SIFT's pyramid is built) has the signature of its colour decode bit for bit: every accepted
format, reduced or not, at the enrollment and the query working size, SIFT with the DeepBark
companion (the real ONNX model), and the same photo checks."""

from __future__ import annotations

import io
from dataclasses import replace

import cv2
import numpy as np
import pytest

from indexer.core.imageio import ReducedImage, decode_image, grey_image, photo_size
from indexer.core.signatures import compute_signature_pair, make_backend, preset
from indexer.serving.defaults import QUERY_MAX_SIDE
from indexer.serving.photo_checks import measure_photo

ENROLL = preset("sift")  # working size 1600 px, CLAHE: the served signature
QUERY = replace(ENROLL, max_side=QUERY_MAX_SIDE)


def texture(width: int, height: int, seed: int = 0) -> np.ndarray:
    """(height, width, 3) u8: band-pass noise with a colour cast per channel, so that the grey
    conversion has work to do."""
    rng = np.random.default_rng(seed)
    channels = []
    for c in range(3):
        grey = np.zeros((height, width), np.float32)
        for cell, weight in ((8, 0.5), (32, 1.0), (128, 0.8)):
            coarse = rng.standard_normal((height // cell + 2, width // cell + 2)).astype(np.float32)
            grey += weight * cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
        channels.append(np.clip(100 + 30 * c + 40 * grey / grey.std(), 0, 255).astype(np.uint8))
    return np.dstack(channels)


def encoded(kind: str, picture: np.ndarray) -> bytes:
    """The picture (H, W, 3) BGR in one accepted format."""
    if kind == "png-rgb8":
        return cv2.imencode(".png", picture)[1].tobytes()
    if kind == "png-rgba16":
        alpha = np.full(picture.shape[:2], 65535, np.uint16)
        return cv2.imencode(".png", np.dstack([picture.astype(np.uint16) * 257, alpha]))[1].tobytes()
    if kind == "jpeg":
        return cv2.imencode(".jpg", picture, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    if kind == "webp":
        return cv2.imencode(".webp", picture, [cv2.IMWRITE_WEBP_QUALITY, 80])[1].tobytes()
    import pillow_heif
    from PIL import Image

    pillow_heif.register_heif_opener()
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(picture[..., ::-1])).save(buffer, "HEIF", quality=90)
    return buffer.getvalue()


@pytest.fixture(scope="module")
def backends():
    return make_backend("sift"), make_backend("deepbark")


@pytest.fixture(scope="module")
def large():
    return texture(3300, 2480)  # decoded reduced by 2 (1650 × 1240) at the 1,600 px working size


@pytest.mark.parametrize("kind, confs", [
    ("png-rgb8", (ENROLL, QUERY)), ("png-rgba16", (ENROLL,)), ("jpeg", (ENROLL, QUERY)), ("webp", (ENROLL,)),
    ("heic", (ENROLL,)),
])
def test_the_grey_decode_of_a_large_photo_gives_its_colour_decodes_signatures_bit_for_bit(kind, confs, large,
                                                                                           backends):
    data = encoded(kind, large)
    colour = decode_image(data, max_side=ENROLL.max_side)
    grey = decode_image(data, max_side=ENROLL.max_side, grey=True)
    assert isinstance(grey, ReducedImage) and grey.shape == colour.shape[:2] == (1240, 1650)
    assert photo_size(grey) == photo_size(colour) == (3300, 2480)
    for conf in confs:
        from_colour = compute_signature_pair(colour, None, *backends, conf)
        from_grey = compute_signature_pair(grey, None, *backends, conf)
        for a, b in zip(from_colour, from_grey, strict=True):
            assert len(a) == conf.max_keypoints
            assert a.keypoints.tobytes() == b.keypoints.tobytes()
            assert a.descriptors.tobytes() == b.descriptors.tobytes()
            assert a.descriptor_model == b.descriptor_model
    assert measure_photo(colour, from_colour[0].keypoints) == measure_photo(grey, from_grey[0].keypoints)


def test_the_grey_decode_of_a_photo_within_the_working_size_gives_its_colour_decodes_signatures(backends):
    data = encoded("png-rgb8", texture(1200, 900, seed=1))
    colour, grey = decode_image(data, max_side=ENROLL.max_side), decode_image(data, max_side=ENROLL.max_side,
                                                                             grey=True)
    assert not isinstance(grey, ReducedImage) and grey.shape == (900, 1200)
    for a, b in zip(compute_signature_pair(colour, None, *backends, ENROLL),
                    compute_signature_pair(grey, None, *backends, ENROLL), strict=True):
        assert len(a) > 100
        assert a.keypoints.tobytes() == b.keypoints.tobytes() and a.descriptors.tobytes() == b.descriptors.tobytes()


def test_grey_image_is_opencvs_grey_conversion_and_keeps_the_photos_size():
    colour = decode_image(encoded("jpeg", texture(3300, 2480, seed=2)), max_side=ENROLL.max_side)
    grey = grey_image(colour)
    assert np.array_equal(grey, cv2.cvtColor(np.asarray(colour), cv2.COLOR_BGR2GRAY))
    assert photo_size(grey) == (3300, 2480)
    assert grey_image(grey) is grey
