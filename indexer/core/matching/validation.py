"""Checks of the arrays and parameters every scoring function takes, with the message that
names the bad argument."""

from __future__ import annotations

import math

import numpy as np

from indexer.core.matching.results import MatchTable


def _descriptors(name: str, desc: np.ndarray) -> np.ndarray:
    arr = np.asarray(desc)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be (N, D); got shape {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def _pair(desc_q: np.ndarray, desc_db: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = _descriptors("desc_q", desc_q)
    db = _descriptors("desc_db", desc_db)
    if q.shape[1] != db.shape[1]:
        raise ValueError(f"descriptor widths differ: query {q.shape[1]}, database {db.shape[1]}")
    return q, db


def _keypoints(name: str, kp: np.ndarray, n: int | None = None) -> np.ndarray:
    arr = np.asarray(kp)
    if arr.ndim != 2 or arr.shape[1] < 2:
        raise ValueError(f"{name} must be (N, 4) (or at least (N, 2)); got shape {arr.shape}")
    if n is not None and len(arr) != n:
        raise ValueError(f"{name} has {len(arr)} keypoints but its descriptors have {n} rows")
    xy = np.asarray(arr[:, :2], dtype=np.float64)
    if not np.isfinite(xy).all():
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return xy


def _check_table(table: MatchTable, n_query: int, n_database: int) -> None:
    if table.n_query != n_query or table.n_database != n_database:
        raise ValueError(
            f"precomputed table is for {table.n_query}×{table.n_database} descriptors, "
            f"not {n_query}×{n_database}"
        )


def _gv_parameters(alpha: int, rho: float) -> int:
    if isinstance(alpha, bool) or int(alpha) != alpha or alpha < 1:
        raise ValueError(f"alpha must be a positive integer; got {alpha!r}")
    if not (0.0 < float(rho) <= 1.0):
        raise ValueError(f"rho must be in (0, 1]; got {rho!r}")
    return max(1, math.ceil(float(rho) * int(alpha) - 1e-9))
