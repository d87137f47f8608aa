"""The similarity check: the matches of two photos that one similarity transform explains,
beyond GV's local agreement."""

from __future__ import annotations

import cv2
import numpy as np

from indexer.core.matching.pairs import unique_pairs
from indexer.core.matching.results import MatchSet
from indexer.core.matching.validation import _keypoints

# RANSAC draws (2 matches each) of the similarity fit; its random generator is seeded per call,
# so that one pair of signatures always gets the same answer.
SIMILARITY_ITERATIONS = 2000
SIMILARITY_CONFIDENCE = 0.999
# The transform the check fits: a similarity (4 degrees of freedom, the service's), an affine map
# (6: a turned camera's foreshortening) or a homography (8: a plane seen from anywhere);
# docs/eval/field_photos.md measures them on oblique field photos.
CHECK_MODELS = ("similarity", "affine", "homography")


def keypoint_extent(keypoints: np.ndarray) -> float:
    """The longer side of the bounding box of keypoints (N, 4) or (N, 2), in their pixels (0 for
    fewer than 2): the size a relative tolerance of `similarity_check` is measured against."""
    xy = np.asarray(keypoints, np.float64).reshape(len(keypoints), -1)[:, :2]
    return float(np.ptp(xy, axis=0).max()) if len(xy) >= 2 else 0.0


def similarity_check(kp_q: np.ndarray, kp_db: np.ndarray, verified: np.ndarray, putative: np.ndarray,
                     tolerance: float, model: str = "similarity") -> MatchSet:
    """The matches of two photos that one similarity transform (rotation, scale, translation) of
    the query onto the database photo explains.

    GV's neighbourhood check accepts clusters of matches that agree locally; two photos of one
    bark surface agree globally as well, up to the relief's parallax. The transform is fitted by
    RANSAC (OpenCV's `estimateAffinePartial2D`) to the GV-accepted matches `verified` (V, 2), and
    every putative match (P, 2) it maps to within `tolerance` · the database keypoints' extent
    (`keypoint_extent`) is kept: under a light change, a true match GV dropped for want of matched
    neighbours is counted again, while a chance match lands that close to the transform rarely.
    kp_q (Nq, 4), kp_db (Ndb, 4); pairs are (query index, database index), putative a superset of
    verified (the mutual nearest neighbours of one or more descriptors of the same keypoints).
    Returns the kept putative pairs (sorted, unique); empty when fewer than 2 matches are verified
    (fewer than 3 for an affine map, 4 for a homography). `model` (`CHECK_MODELS`): the transform
    fitted, a similarity by default.
    """
    if model not in CHECK_MODELS:
        raise ValueError(f"model must be one of {', '.join(CHECK_MODELS)}, got {model!r}")
    xy_q = _keypoints("kp_q", kp_q)
    xy_db = _keypoints("kp_db", kp_db)
    verified = np.asarray(verified, np.int64).reshape(-1, 2)
    putative = np.asarray(putative, np.int64).reshape(-1, 2)
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a number > 0, got {tolerance!r}")
    for name, pairs in (("verified", verified), ("putative", putative)):
        if len(pairs) and (pairs.min() < 0 or pairs[:, 0].max() >= len(xy_q) or pairs[:, 1].max() >= len(xy_db)):
            raise ValueError(f"{name} pairs hold keypoint indices outside the images")
    if len(verified) < 2 + CHECK_MODELS.index(model) or len(putative) == 0:
        return MatchSet.empty()
    limit = float(tolerance) * keypoint_extent(xy_db)
    if limit <= 0:
        return MatchSet.empty()
    cv2.setRNGSeed(0)
    source, target = xy_q[verified[:, 0]].astype(np.float32), xy_db[verified[:, 1]].astype(np.float32)
    if model == "homography":
        transform, _ = cv2.findHomography(source, target, cv2.RANSAC, limit, maxIters=SIMILARITY_ITERATIONS,
                                          confidence=SIMILARITY_CONFIDENCE)
    else:
        fit = cv2.estimateAffinePartial2D if model == "similarity" else cv2.estimateAffine2D
        transform, _ = fit(source, target, method=cv2.RANSAC, ransacReprojThreshold=limit,
                           maxIters=SIMILARITY_ITERATIONS, confidence=SIMILARITY_CONFIDENCE)
    if transform is None:
        return MatchSet.empty()
    pairs = unique_pairs(putative, len(xy_db))
    points = xy_q[pairs[:, 0]].astype(np.float64)
    if model == "homography":
        projected = points @ transform[:, :2].T + transform[:, 2]
        depth = projected[:, 2:3]
        mapped = np.where(np.abs(depth) > 1e-12, projected[:, :2] / np.where(depth == 0, 1, depth), np.inf)
    else:
        mapped = points @ transform[:, :2].T + transform[:, 2]
    near = np.linalg.norm(mapped - xy_db[pairs[:, 1]], axis=1) <= limit
    return MatchSet(pairs[near])
