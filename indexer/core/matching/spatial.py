"""The α spatial nearest neighbours of every keypoint of one photo, which GV's neighbourhood
check reads; computed once a photo and passed along."""

from __future__ import annotations

import numpy as np

from indexer.core.matching.validation import _keypoints

# Rows of the pairwise spatial distance matrix (and matches of GV's support check) handled at
# once: bounds memory for large N.
BLOCK_ELEMENTS = 1 << 22


def spatial_neighbours(keypoints: np.ndarray, alpha: int = 15) -> np.ndarray:
    """The alpha nearest other keypoints of every keypoint, by (x, y) distance.

    keypoints (N, 4) (or (N, 2)) -> (N, min(alpha, N - 1)) int32, each row sorted by index (a
    set). Exact: distances in float64; ties at the alpha-th distance go to the lowest indices.
    Depends on one image only, so it can be computed once per image and passed to
    `geometric_verification` (neighbours_q= / neighbours_db=).
    """
    if isinstance(alpha, bool) or int(alpha) != alpha or alpha < 1:
        raise ValueError(f"alpha must be a positive integer; got {alpha!r}")
    xy = _keypoints("keypoints", keypoints)
    n = len(xy)
    a = min(int(alpha), n - 1)
    if a <= 0:
        return np.zeros((n, 0), np.int32)
    if a == n - 1:  # everyone else is a neighbour
        others = ~np.eye(n, dtype=bool)
        return np.nonzero(others)[1].reshape(n, a).astype(np.int32)
    out = np.empty((n, a), np.int32)
    block = max(1, BLOCK_ELEMENTS // n)
    for start in range(0, n, block):  # blocks of rows, to bound memory; not a loop over matches
        stop = min(n, start + block)
        d = np.subtract.outer(xy[start:stop, 0], xy[:, 0])
        d *= d
        dy = np.subtract.outer(xy[start:stop, 1], xy[:, 1])
        dy *= dy
        d += dy
        d[np.arange(stop - start), np.arange(start, stop)] = np.inf
        kth = np.partition(d, a - 1, axis=1)[:, a - 1 : a]
        mask = d <= kth
        excess = np.flatnonzero(mask.sum(axis=1) > a)  # rows with ties at the alpha-th distance
        if len(excess):
            sub = d[excess]
            below = sub < kth[excess]
            tied = sub == kth[excess]
            short = a - below.sum(axis=1)
            mask[excess] = below | (tied & (np.cumsum(tied, axis=1) <= short[:, None]))
        out[start:stop] = np.nonzero(mask)[1].reshape(stop - start, a)
    return out


def _neighbours_for(name: str, given: np.ndarray | None, kp_xy: np.ndarray, alpha: int) -> np.ndarray:
    expected = (len(kp_xy), max(0, min(int(alpha), len(kp_xy) - 1)))
    if given is None:
        return spatial_neighbours(kp_xy, alpha)
    arr = np.asarray(given)
    if arr.shape != expected or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must be integer {expected} (spatial_neighbours(kp, alpha)); got {arr.dtype} {arr.shape}")
    if arr.size and (arr.min() < 0 or arr.max() >= len(kp_xy)):
        raise ValueError(f"{name} holds indices outside 0..{len(kp_xy) - 1}")
    return arr
