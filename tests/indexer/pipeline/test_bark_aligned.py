"""Bark-Aligned tuples: the training points' detector, greedy spacing, matching a photo's own
keypoints, and the cut, on synthetic frame photos aligned by `barkid align`."""

from __future__ import annotations

import cv2
import numpy as np

from indexer.core.imageio import read_image
from indexer.pipeline.align import align_photo
from indexer.pipeline.align_conf import AlignConf
from indexer.pipeline.bark_aligned import bark_aligned, greedy_spacing, match_detections, photo_keypoints
from indexer.pipeline.markers import ReferenceFrame
from tests.indexer.pipeline.conftest import manifest_of


def test_greedy_spacing_equals_the_brute_force_greedy():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 400, (3000, 2))
    order = np.argsort(-rng.random(3000), kind="stable")
    kept = greedy_spacing(xy, order, 32.0)
    d = np.linalg.norm(xy[kept][:, None] - xy[kept][None], axis=-1)
    assert d[~np.eye(len(kept), dtype=bool)].min() >= 32.0
    brute = []  # a candidate is dropped exactly when an earlier kept point is closer than 32 px
    for i in order:
        if all(np.linalg.norm(xy[i] - xy[j]) >= 32.0 for j in brute):
            brute.append(i)
    assert kept.tolist() == brute and len(kept) > 50


def test_match_detections_picks_the_nearest_detection_of_a_similar_size():
    rng = np.random.default_rng(1)
    detections = np.c_[rng.uniform(0, 300, (2000, 2)), rng.uniform(2, 20, 2000), rng.uniform(0, 360, 2000)]
    queries = np.c_[rng.uniform(0, 300, (500, 2)), rng.uniform(2, 20, 500), np.zeros(500)]
    got = match_detections(queries, detections, 2.0, (0.7, 1.4))
    for q, g in zip(queries, got):
        dist = np.linalg.norm(detections[:, :2] - q[:2], axis=1)
        ratio = detections[:, 2] / q[2]
        ok = (dist <= 2.0) & (ratio >= 0.7) & (ratio <= 1.4)
        expected = int(np.flatnonzero(ok)[np.argmin(dist[ok])]) if ok.any() else -1
        assert g == expected
    assert (got >= 0).sum() > 10


def test_match_detections_takes_the_nearest_angle_among_repeated_keypoints_and_copes_with_none():
    # SIFT repeats a keypoint at one place once per orientation peak: the angle decides.
    detections = np.array([[10, 10, 5, 30], [10, 10, 5, 200], [10, 10, 5, 95], [50, 50, 5, 0]], np.float32)
    queries = np.array([[10.5, 10, 5, 190], [10, 10, 5, 100], [30, 30, 5, 0], [50, 50, 50, 0]], np.float32)
    assert match_detections(queries, detections, 2.0, (0.7, 1.4)).tolist() == [1, 2, -1, -1]
    # detections within the radius but none of a similar size: no match, no error
    assert match_detections(queries[3:], detections, 2.0, (0.7, 1.4)).tolist() == [-1]


def test_detection_blur_finds_fewer_and_larger_keypoints(synth_small):
    manifest = manifest_of(synth_small)
    frame = ReferenceFrame.from_manifest(manifest["reference_frame"])
    photo = align_photo(read_image(synth_small / manifest["surfaces"][0]["images"][0]["file"]), frame,
                        frame.inset_quad(frame.margin_for(None)), AlignConf())
    grey = cv2.cvtColor(photo.crop, cv2.COLOR_BGR2GRAY)
    _, sharp = photo_keypoints(grey, photo.mask, AlignConf(detect_sigma=0.0))
    prepared, blurred = photo_keypoints(grey, photo.mask, AlignConf(detect_sigma=3.0))
    assert 0 < len(blurred) < len(sharp)
    assert np.median(blurred.keypoints[:, 2]) > np.median(sharp.keypoints[:, 2])
    # every keypoint lies on bark, and its border distance is the crop's bark-distance map there
    x, y = np.round(blurred.keypoints[:, :2]).astype(int).T
    assert (photo.mask[y, x] == 255).all() and np.array_equal(blurred.border_distance, prepared.allowed[y, x])
    # the blur lowers every DoG response; a lower contrast threshold finds the weaker ones again
    _, lower = photo_keypoints(grey, photo.mask, AlignConf(detect_sigma=3.0, detect_contrast=0.02))
    assert len(lower) > len(blurred)
    assert lower.response.min() < blurred.response.min()


def test_bark_aligned_is_deterministic_and_both_patch_modes_cut_the_same_points(synth_small):
    manifest = manifest_of(synth_small)
    frame = ReferenceFrame.from_manifest(manifest["reference_frame"])
    quad = frame.inset_quad(frame.margin_for(None))
    photos = [align_photo(read_image(synth_small / im["file"]), frame, quad, AlignConf())
              for im in manifest["surfaces"][1]["images"][:3]]
    args = ([cv2.cvtColor(p.crop, cv2.COLOR_BGR2GRAY) for p in photos], [p.mask for p in photos],
            [p.H_R_to_crop for p in photos])
    one, two = bark_aligned(*args, AlignConf()), bark_aligned(*args, AlignConf())
    assert np.array_equal(one.patches, two.patches) and np.array_equal(one.points, two.points)
    thesis = bark_aligned(*args, AlignConf(patch_mode="thesis"))
    assert thesis.patches.shape[1:] == (3, 64, 64) and len(thesis.points) > 0 and len(one.points) > 0
    shared = {tuple(p) for p in one.points.tolist()} & {tuple(p) for p in thesis.points.tolist()}
    assert len(shared) >= 0.5 * min(len(one.points), len(thesis.points))  # same candidates, other cut
    assert np.isfinite(thesis.frames).all() and np.all(thesis.frames[..., 2] > 0)
    # points are at least 32 px apart in R
    d = np.linalg.norm(one.points[:, None, :2] - one.points[None, :, :2], axis=-1)
    assert d[~np.eye(len(d), dtype=bool)].min() >= 32.0
