"""BoW distance (thesis §2.8): the first-stage ranking of the database."""

from __future__ import annotations

import numpy as np


def bow_distance(bow_q: np.ndarray, bows_db: np.ndarray) -> np.ndarray:
    """Squared l2 distance between one BoW and many (thesis §2.8: l2-normalised TF-IDF BoWs).

    bow_q (k,), bows_db (n, k) -> (n,) float32, lower = more similar. For unit BoWs this is
    2 - 2·cos, so the ranking equals the cosine ranking.
    """
    q = np.asarray(bow_q, dtype=np.float32)
    db = np.asarray(bows_db, dtype=np.float32)
    if q.ndim != 1:
        raise ValueError(f"bow_q must be (k,); got shape {q.shape}")
    if db.ndim != 2 or db.shape[1] != q.shape[0]:
        raise ValueError(f"bows_db must be (n, {q.shape[0]}); got shape {db.shape}")
    if not (np.isfinite(q).all() and np.isfinite(db).all()):
        raise ValueError("BoW vectors contain NaN or infinite values")
    dist = np.einsum("ij,ij->i", db, db)
    dist += np.float32(q @ q)
    dist -= 2.0 * (db @ q)
    np.maximum(dist, 0.0, out=dist)
    return dist.astype(np.float32, copy=False)
