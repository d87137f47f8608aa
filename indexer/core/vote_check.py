"""The vote check: a photo's votes that one similarity transform of the query explains.

The vote pre-filter (`indexer.store.vote_index`) pairs every query descriptor with its K nearest
enrolled descriptors. Under a strong change of light most true pairs fail Lowe's ratio and GV's
neighbourhood test, yet they still sit among the K nearest; chance pairs scatter. So a photo's
vote pairs are fitted with one similarity transform by RANSAC (OpenCV's
`estimateAffinePartial2D`), as `matching.similarity_check` fits GV's matches, and the pairs it
maps to within `tolerance` · the photo's keypoint extent are kept, one per query keypoint and one
per enrolled keypoint (the nearest first). Their count is the photo's vote score — HotSpotter's
LNBNN votes with spatial verification (docs/decisions/registry-prefilter.md).
"""

from __future__ import annotations

import cv2
import numpy as np

from indexer.core.matching import SIMILARITY_CONFIDENCE, SIMILARITY_ITERATIONS, keypoint_extent

MIN_PAIRS = 3


def vote_check(kp_q: np.ndarray, kp_db: np.ndarray, pairs: np.ndarray, tolerance: float) -> np.ndarray:
    """The vote pairs (P, 2) (query keypoint, enrolled keypoint), nearest neighbour first, that one
    similarity transform explains, one-to-one. kp_q (Nq, ≥2), kp_db (Ndb, ≥2) -> (M, 2) int64."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a number > 0, got {tolerance!r}")
    xy_q = np.asarray(kp_q, np.float64).reshape(len(kp_q), -1)[:, :2]
    xy_db = np.asarray(kp_db, np.float64).reshape(len(kp_db), -1)[:, :2]
    if len(pairs) and (pairs.min() < 0 or pairs[:, 0].max() >= len(xy_q) or pairs[:, 1].max() >= len(xy_db)):
        raise ValueError("pairs hold keypoint indices outside the images")
    limit = float(tolerance) * keypoint_extent(xy_db)
    if len(pairs) < MIN_PAIRS or limit <= 0:
        return np.zeros((0, 2), np.int64)
    cv2.setRNGSeed(0)
    transform, _ = cv2.estimateAffinePartial2D(
        xy_q[pairs[:, 0]].astype(np.float32), xy_db[pairs[:, 1]].astype(np.float32), method=cv2.RANSAC,
        ransacReprojThreshold=limit, maxIters=SIMILARITY_ITERATIONS, confidence=SIMILARITY_CONFIDENCE)
    if transform is None:
        return np.zeros((0, 2), np.int64)
    mapped = xy_q[pairs[:, 0]] @ transform[:, :2].T + transform[:, 2]
    kept = pairs[np.linalg.norm(mapped - xy_db[pairs[:, 1]], axis=1) <= limit]
    kept = kept[np.sort(np.unique(kept[:, 0], return_index=True)[1])]  # one per query keypoint, nearest first
    kept = kept[np.sort(np.unique(kept[:, 1], return_index=True)[1])]  # one per enrolled keypoint
    return kept[np.lexsort((kept[:, 1], kept[:, 0]))]
