"""Distinct (query, database) keypoint pairs, as the similarity check and the service's fusion
count them."""

from __future__ import annotations

import numpy as np


def unique_pairs(pairs: np.ndarray, n_db: int) -> np.ndarray:
    """The distinct rows of `pairs` (P, 2) (query index, database index < n_db), in the order
    `np.unique(axis=0)` gives, as (U, 2) int32; one int64 key a pair, several times faster."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int32)
    keys = np.unique(pairs[:, 0] * int(n_db) + pairs[:, 1])
    return np.stack([keys // n_db, keys % n_db], axis=1).astype(np.int32)
