"""The photo checks (`indexer.serving.photo_checks`): what they measure and what they refuse."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from indexer.core.imageio import decode_image
from indexer.core.signatures import SIGNATURE_PRESETS, compute_signature, make_backend
from indexer.serving.errors import BlurredPhoto, BrightPhoto, DarkPhoto, FewKeypoints, LittleBark, UnusablePhoto
from indexer.serving.photo_checks import PHOTO_LIMITS, PhotoMeasures, check_photo, measure_photo
from indexer.synth.cropped import Shot, render_cropped_surface


@pytest.fixture(scope="module")
def bark() -> np.ndarray:
    _, photos = render_cropped_surface(0, 1, [Shot("standard", "left", 0)])
    return decode_image(photos[0])


def measured(image: np.ndarray) -> PhotoMeasures:
    signature = compute_signature(image, None, make_backend("sift"), SIGNATURE_PRESETS["sift"])
    return measure_photo(image, signature.keypoints)


def test_a_sharp_bark_photo_passes_every_check(bark):
    measures = measured(bark)
    check_photo(measures, PHOTO_LIMITS, "bark.jpg")
    assert measures.coverage == 1.0 and measures.keypoints >= PHOTO_LIMITS.min_keypoints


def test_sharpness_falls_with_blur_whatever_the_contrast(bark):
    values = [measured(cv2.GaussianBlur(bark, (0, 0), s) if s else bark).sharpness for s in (0, 2, 4, 8)]
    assert values == sorted(values, reverse=True)
    low_contrast = (bark.astype(np.float32) * 0.5 + 60).astype(np.uint8)
    assert measured(low_contrast).sharpness == pytest.approx(values[0], rel=0.1)


def test_coverage_is_the_share_of_the_photo_that_holds_keypoints(bark):
    half = bark.copy()
    half[:, bark.shape[1] // 2:] = 110
    assert measured(half).coverage == pytest.approx(0.5, abs=0.1)


@pytest.mark.parametrize(("change", "error"), [
    ("brightness", DarkPhoto), ("bright", BrightPhoto), ("clipped", BrightPhoto),
    ("sharpness", BlurredPhoto), ("keypoints", FewKeypoints), ("coverage", LittleBark)])
def test_each_limit_missed_raises_its_own_problem_with_measure_limit_and_advice(change, error):
    ok = PhotoMeasures(sharpness=3.0, brightness=0.4, clipped=0.0, keypoints=400, coverage=1.0)
    values = {"brightness": {"brightness": 0.01}, "bright": {"brightness": 0.99}, "clipped": {"clipped": 0.9},
              "sharpness": {"sharpness": 1.0}, "keypoints": {"keypoints": 3}, "coverage": {"coverage": 0.05}}[change]
    bad = PhotoMeasures(**{**ok.__dict__, **values})
    check_photo(ok, PHOTO_LIMITS, "ok.jpg")
    with pytest.raises(error) as caught:
        check_photo(bad, PHOTO_LIMITS, "bad.jpg", photo=1)
    assert isinstance(caught.value, UnusablePhoto) and caught.value.photo == 1
    assert "bad.jpg" in str(caught.value) and "again" in caught.value.advice
    assert caught.value.measured == pytest.approx(list(values.values())[0])


def test_coverage_of_a_photo_decoded_reduced_is_measured_in_the_full_photos_frame(bark):
    half = bark.copy()
    half[:, bark.shape[1] // 2:] = 110
    side = SIGNATURE_PRESETS["sift"].max_side
    factor = 2 * side / max(half.shape[:2]) + 0.5
    large = cv2.resize(half, None, fx=factor, fy=factor, interpolation=cv2.INTER_CUBIC)
    ok, png = cv2.imencode(".png", large)
    reduced = decode_image(png.tobytes(), max_side=side)
    assert max(reduced.shape[:2]) < max(large.shape[:2])  # decoded reduced: keypoints come in the full frame
    assert measured(reduced).coverage == pytest.approx(0.5, abs=0.1)
