"""The one SIFT detector: the training points `barkid align` cuts Bark-Aligned patches around and the
query points a signature describes are the same keypoints for the same photo and settings."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from indexer.core import signatures
from indexer.core.keypoints import (
    BAND_ALIGN,
    BAND_OVERLAP,
    bark_distance,
    detect_keypoints,
    detection_bands,
    prepare,
    working_factor,
)
from indexer.pipeline.align_conf import AlignConf
from indexer.pipeline.bark_aligned import photo_keypoints, training_keypoints


def _rows(keypoints: np.ndarray) -> set[tuple[float, ...]]:
    return {tuple(k) for k in keypoints.tolist()}


@pytest.mark.parametrize("normalise", ["none", "clahe:2:8"])
def test_training_points_and_query_points_are_the_same_keypoints(crop, normalise):
    image, mask = crop
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    align_conf = AlignConf(detect_sigma=3.0, detect_contrast=signatures.CONTRAST_THRESHOLD, detect_normalise=normalise)
    # The signature at the same settings: the crop's own resolution (φ = 1, as `barkid align
    # --downsize 1` and the presets), the same blur, threshold, normalisation and border, no cap.
    query_conf = signatures.preset("sift", sigma=align_conf.detect_sigma, border=align_conf.border_px,
                                   size_margin=0.0, max_keypoints=100_000, normalise=normalise)
    assert query_conf.phi == 1.0 and query_conf.contrast_threshold == align_conf.detect_contrast
    _, found = photo_keypoints(grey, mask, align_conf)
    training = _rows(training_keypoints(found, align_conf).keypoints)
    query = _rows(signatures.detect_keypoints(signatures.prepare(image, mask, query_conf), query_conf))
    assert len(training & query) > 50
    # Bit for bit the same keypoints; the only ones on one side alone lie where the two sides'
    # bark-distance maps (exact for training points, OpenCV's 5×5 approximation for the stored
    # signatures: `indexer.core.keypoints`) fall on opposite sides of the border.
    exact, approximate = bark_distance(mask, exact=True), bark_distance(mask, exact=False)
    for x, y, *_ in training ^ query:
        col, row = int(np.round(x)), int(np.round(y))
        assert (exact[row, col] >= align_conf.border_px) != (approximate[row, col] >= align_conf.border_px)
    assert len(training ^ query) <= 0.03 * len(training | query)
    # Every detection, border or not: the training side keeps those on bark, the query side (its
    # settings at border 0) every one, on bark or not.
    everywhere_conf = signatures.preset("sift", sigma=3.0, border=0.0, size_margin=0.0, max_keypoints=100_000,
                                        normalise=normalise)
    everywhere = _rows(signatures.detect_keypoints(signatures.prepare(image, mask, everywhere_conf), everywhere_conf))
    on_bark = _rows(found.keypoints)
    assert on_bark <= everywhere
    assert all(mask[int(np.round(y)), int(np.round(x))] == 0 for x, y, *_ in everywhere - on_bark)


def test_the_bark_distance_maps_differ_at_the_image_edge_and_agree_on_straight_borders():
    bark = np.full((40, 60), 255, np.uint8)
    bark[:, 45:] = 0
    exact, approximate = bark_distance(bark, exact=True), bark_distance(bark, exact=False)
    assert exact[20, 0] == 1.0 and approximate[20, 0] == 0.0  # past the edge / the edge pixel itself
    assert exact[20, 30] == approximate[20, 30] == 15.0  # to the non-bark column 45
    assert exact[20, 50] == approximate[20, 50] == 0.0


def test_the_cap_keeps_the_strongest_in_a_canonical_order_and_no_cap_keeps_the_detectors_order(crop):
    image, mask = crop
    prepared = prepare(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), mask, sigma=1.0, exact_distance=False)
    every = detect_keypoints(prepared, contrast_threshold=0.04, border=16.0, size_margin=1.0)
    capped = detect_keypoints(prepared, contrast_threshold=0.04, border=16.0, size_margin=1.0, max_keypoints=100)
    assert len(capped) == 100 < len(every)
    assert np.all(np.diff(capped.response) <= 0)  # strongest first
    assert capped.response.min() >= np.sort(every.response)[-100]
    # OpenCV's own order: by x, then y (its duplicate removal sorts them)
    assert np.all(np.diff(every.keypoints[:, 0]) >= 0)
    assert np.all(every.border_distance >= 16.0 + every.keypoints[:, 2])


@pytest.mark.parametrize("width, height", [(6292, 6292), (1600, 1600), (3000, 4000), (9000, 2000)])
def test_the_working_frame_holds_no_more_pixels_than_a_4_3_frame_of_the_working_size(width, height):
    factor = working_factor(width, height, 1.0, 1600)
    assert (width / factor) * (height / factor) <= 1600 * 1200 * (1 + 1e-9)
    assert max(width, height) / factor <= 1600 * (1 + 1e-9)


@pytest.mark.parametrize("width, height", [(1600, 1200), (4032, 3024), (1200, 1600), (1000, 900)])
def test_a_4_3_or_smaller_photo_keeps_the_working_size_of_its_long_side(width, height):
    expected = max(1.0, max(width, height) / 1600)
    assert working_factor(width, height, 1.0, 1600) == pytest.approx(expected)


@pytest.mark.parametrize("shape", [(1200, 1600), (1600, 1200), (1386, 1386), (1200, 4000)])
def test_detection_bands_split_the_long_side_on_the_octave_grid_and_fit_the_budget(shape):
    axis, bands = detection_bands(shape, signatures.DETECT_MAX_PIXELS)
    length, across = (shape[1], shape[0]) if axis == 1 else shape
    assert length == max(shape)
    assert len(bands) >= 2
    owns = [(own_lo, own_hi) for _, _, own_lo, own_hi in bands]
    assert owns[0][0] == 0 and owns[-1][1] == length
    assert all(a[1] == b[0] for a, b in zip(owns, owns[1:]))  # every column (or row) owned once
    assert all(own_lo % BAND_ALIGN == 0 for own_lo, _ in owns)
    for lo, hi, own_lo, own_hi in bands:
        assert lo == max(0, own_lo - BAND_OVERLAP) and hi == min(length, own_hi + BAND_OVERLAP)
        assert (hi - lo) * across <= signatures.DETECT_MAX_PIXELS


def test_a_frame_within_the_budget_is_one_band_and_no_budget_means_the_whole_frame():
    assert detection_bands((960, 1280), signatures.DETECT_MAX_PIXELS) == (1, [(0, 1280, 0, 1280)])
    assert detection_bands((1200, 1600), None) == (1, [(0, 1600, 0, 1600)])


def test_an_enrollment_frame_detected_in_bands_keeps_nearly_every_keypoint_of_the_whole_frame(synth_small):
    manifest = json.loads((synth_small / "manifest.json").read_text())
    backend = signatures.make_backend("sift")
    banded = signatures.preset("sift")
    whole = signatures.preset("sift", detect_max_pixels=None)
    kept = []
    for surface in manifest["surfaces"][:2]:
        image = cv2.imread(str(synth_small / surface["images"][0]["file"]))
        assert image.shape[:2] == (1200, 1600)  # the enrollment frame: two bands
        ours = signatures.compute_signature(image, None, backend, banded)
        reference = signatures.compute_signature(image, None, backend, whole)
        assert len(ours) == len(reference) == banded.max_keypoints
        same = _rows(np.round(ours.keypoints, 3)) & _rows(np.round(reference.keypoints, 3))
        kept.append(len(same) / len(reference))
    assert min(kept) >= 0.95, kept


def test_a_query_frame_is_detected_whole_bit_for_bit(crop):
    image, mask = crop
    query = cv2.resize(image, (1280, 960), interpolation=cv2.INTER_CUBIC)
    backend = signatures.make_backend("sift")
    ours = signatures.compute_signature(query, None, backend, signatures.preset("sift"))
    reference = signatures.compute_signature(query, None, backend, signatures.preset("sift", detect_max_pixels=None))
    assert np.array_equal(ours.keypoints, reference.keypoints)
    assert np.array_equal(ours.descriptors, reference.descriptors)
