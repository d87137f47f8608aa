"""The detector's illumination normalisation (`SignatureConf.normalise`): it moves detection only
when set, "none" is the detector as it always was (same keypoints, same cache keys), and the
descriptors read the original image whatever it is."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from indexer.core.keypoints import detect_keypoints, normalise_illumination, parse_normalisation, prepare, sift
from indexer.core.signatures import SignatureConf, compute_signature, make_backend, preset
from indexer.core.signatures import detect_keypoints as signature_keypoints
from indexer.core.signatures import prepare as signature_prepare

SPECS = ["clahe:2:8", "divide:16", "standardise:16", "log", "gradient:1"]


def test_no_normalisation_detects_on_the_blurred_image_as_opencv_does(crop):
    image, mask = crop
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    default = prepare(grey, mask, sigma=3.0, exact_distance=False)
    none = prepare(grey, mask, sigma=3.0, exact_distance=False, normalise="none")
    assert default.detection is None and none.detection is None
    assert none.detector_input is none.blurred
    found = detect_keypoints(none, contrast_threshold=0.02)
    # The keypoints OpenCV finds on the blurred image itself, in its order (no border, no cap).
    opencv = np.array([(k.pt[0], k.pt[1], k.size, k.angle) for k in sift(0.02).detect(none.blurred, None)],
                      np.float32)
    assert len(found) > 50
    np.testing.assert_array_equal(found.keypoints, opencv)
    np.testing.assert_array_equal(detect_keypoints(default, contrast_threshold=0.02).keypoints, opencv)


@pytest.mark.parametrize("spec", SPECS)
def test_a_normalisation_moves_the_keypoints_and_leaves_the_described_images_alone(crop, spec):
    image, mask = crop
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    none = prepare(grey, mask, sigma=3.0, exact_distance=False)
    even = prepare(grey, mask, sigma=3.0, exact_distance=False, normalise=spec)
    np.testing.assert_array_equal(even.small, none.small)
    np.testing.assert_array_equal(even.blurred, none.blurred)
    np.testing.assert_array_equal(even.allowed, none.allowed)
    assert even.detection.shape == none.blurred.shape and even.detection.dtype == np.uint8
    moved = detect_keypoints(even, contrast_threshold=0.02, border=16.0, size_margin=1.0).keypoints
    kept = detect_keypoints(none, contrast_threshold=0.02, border=16.0, size_margin=1.0).keypoints
    assert len(moved) > 20
    assert {tuple(k) for k in moved.tolist()} != {tuple(k) for k in kept.tolist()}


def test_divide_cancels_a_lamps_slow_falloff():
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.uniform(80, 180, (120, 200)).astype(np.float32), (0, 0), 2.0)
    ramp = np.linspace(0.35, 1.0, 200, dtype=np.float32)[None, :]  # the lamp's falloff across the crop
    flat, lit = (np.clip(texture * gain, 0, 255).astype(np.uint8) for gain in (0.7, ramp))
    bark = np.full(flat.shape, 255, np.uint8)
    before = np.abs(flat.astype(float) - lit).mean()
    after = np.abs(normalise_illumination(flat, bark, "divide:16").astype(float)
                   - normalise_illumination(lit, bark, "divide:16")).mean()
    assert before > 15 and after < 0.15 * before


def test_the_bark_mask_keeps_the_surround_out_of_the_local_mean():
    grey = np.full((60, 80), 100, np.uint8)
    grey[:, 60:] = 250  # a bright painted surround
    bark = np.where(grey == 100, 255, 0).astype(np.uint8)
    out = normalise_illumination(grey, bark, "divide:16")
    assert np.all(out[:, :60] == 128)  # the bark's own mean, however close to the surround


def test_an_unknown_or_malformed_normalisation_is_refused():
    for bad in ["clahe", "clahe:2", "clahe:0:8", "clahe:2:2.5", "divide:-4", "divide:x", "gamma", "", "log:2"]:
        with pytest.raises(ValueError):
            parse_normalisation(bad)
        with pytest.raises(ValueError, match="normalis"):
            SignatureConf("sift", normalise=bad)
    with pytest.raises(ValueError):
        prepare(np.zeros((32, 32), np.uint8), None, exact_distance=False, normalise="gamma")
    assert parse_normalisation("clahe:2:8") == ("clahe", (2.0, 8.0))


def test_a_conf_without_the_field_keeps_its_key_and_one_with_it_gets_its_own():
    assert SignatureConf("sift").normalise == "none"
    assert SignatureConf("sift").key() == SignatureConf("sift", normalise="none").key() == "182da5aed420"
    # A conf stored before the field: no normalisation, keyed as then (the presets now normalise).
    stored = {"descriptor": "sift", "phi": 1.0, "sigma": 3.0, "max_keypoints": 500, "patch_mode": "oriented",
              "border": 16.0, "size_margin": 1.0, "contrast_threshold": 0.02, "max_side": 1600}
    # (and, then as now, no detection bands: `load_signature_conf` gives a stored conf those)
    whole = replace(preset("sift"), detect_max_pixels=None)
    assert SignatureConf(**stored) == replace(whole, normalise="none") != whole
    assert SignatureConf(**stored).key() == replace(whole, normalise="none").key()
    assert preset("sift").normalise == "clahe:2:8" and preset("disk").normalise == "none"
    keys = {SignatureConf(**stored, normalise=spec).key() for spec in SPECS}
    assert len(keys) == len(SPECS) and replace(whole, normalise="none").key() not in keys
    assert whole.key() in keys  # the preset's CLAHE
    assert preset("sift").key() not in keys  # the preset's bands are part of its key


def test_sift_describes_the_original_blurred_image_at_the_normalised_keypoints(crop):
    image, mask = crop
    conf = preset("sift", normalise="clahe:2:8")
    backend = make_backend("sift")
    signature = compute_signature(image, mask, backend, conf)
    prepared = signature_prepare(image, mask, conf)
    keypoints = signature_keypoints(prepared, conf)
    assert len(keypoints) == len(signature) > 20
    np.testing.assert_array_equal(signature.descriptors, backend.describe(prepared.blurred, keypoints))
    assert not np.array_equal(signature.descriptors, backend.describe(prepared.detection, keypoints))
