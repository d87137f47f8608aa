"""Descriptor nearest neighbours from one GEMM per image pair, the `MatchTable` they make, and
the putative set M of GV (mutual nearest neighbours, or the thesis's many-to-one)."""

from __future__ import annotations

import numpy as np

from indexer.core.matching.results import MatchSet, MatchTable
from indexer.core.matching.validation import _check_table, _pair


def _distance_matrix(q: np.ndarray, db: np.ndarray) -> np.ndarray:
    """(Nq, Ndb) float32 squared l2 distances from one GEMM.

    The database side is augmented with |db_j|² (and the query side with a 1) so the GEMM itself
    gives |db_j|² − 2 q_i·db_j (129 columns cost the same as 128); one pass adds |q_i|².
    """
    q_aug = np.empty((len(q), q.shape[1] + 1), np.float32)
    np.multiply(q, np.float32(-2.0), out=q_aug[:, :-1])
    q_aug[:, -1] = 1.0
    db_aug = np.empty((len(db), db.shape[1] + 1), np.float32)
    db_aug[:, :-1] = db
    db_aug[:, -1] = np.einsum("ij,ij->i", db, db)
    d = q_aug @ db_aug.T
    d += np.einsum("ij,ij->i", q, q)[:, None]
    return d


def nearest_neighbours(desc_q: np.ndarray, desc_db: np.ndarray, k: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """k nearest database descriptors of every query descriptor (exact, squared l2).

    desc_q (Nq, D), desc_db (Ndb, D) -> (dist2 (Nq, k) float32 ascending, index (Nq, k) int32);
    columns beyond Ndb are inf / -1. Ties go to the lowest database index (for k > 4, a tie at
    the k-th distance itself may go either way).
    """
    if isinstance(k, bool) or int(k) != k or k < 1:
        raise ValueError(f"k must be a positive integer; got {k!r}")
    q, db = _pair(desc_q, desc_db)
    nq, ndb = len(q), len(db)
    dist2 = np.full((nq, k), np.inf, np.float32)
    index = np.full((nq, k), -1, np.int32)
    if nq == 0 or ndb == 0:
        return dist2, index
    d = _distance_matrix(q, db)
    rows = np.arange(nq)
    kk = min(k, ndb)
    if kk <= 4:  # repeated argmin beats a partition for the small k of LR / GV
        for col in range(kk):
            j = d.argmin(axis=1)
            index[:, col] = j
            dist2[:, col] = np.maximum(d[rows, j], 0.0)
            d[rows, j] = np.inf
    else:
        part = np.argpartition(d, kk - 1, axis=1)[:, :kk]
        vals = np.take_along_axis(d, part, axis=1)
        order = np.lexsort((part, vals), axis=1)
        index[:, :kk] = np.take_along_axis(part, order, axis=1)
        dist2[:, :kk] = np.maximum(np.take_along_axis(vals, order, axis=1), 0.0)
    return dist2, index


def match_table(desc_q: np.ndarray, desc_db: np.ndarray, *, second: bool = True) -> MatchTable:
    """Nearest and second-nearest neighbours, and mutual pairs, from a single distance matrix.

    Compute it once per (query, candidate) and pass it as ``table=`` to `lowe_ratio`,
    `putative_matches` and `geometric_verification` to score LR and GV with one GEMM.
    second=False skips the second neighbour (only LR reads it; ``index[:, 1]`` is then -1).
    """
    q, db = _pair(desc_q, desc_db)
    nq, ndb = len(q), len(db)
    index = np.full((nq, 2), -1, np.int32)
    dist2 = np.full((nq, 2), np.inf, np.float32)
    if nq == 0 or ndb == 0:
        return MatchTable(index, dist2, np.full(ndb, -1, np.int32))
    d = _distance_matrix(q, db)
    rows = np.arange(nq)
    j1 = d.argmin(axis=1)
    best = d[rows, j1]
    column_min = d.min(axis=0)  # vectorises well, unlike argmin(axis=0)
    mutual_rows = np.flatnonzero(best <= column_min[j1])  # ascending: the lowest i wins a column
    columns, first = np.unique(j1[mutual_rows], return_index=True)
    reverse = np.full(ndb, -1, np.int32)
    reverse[columns] = mutual_rows[first]
    index[:, 0] = j1
    dist2[:, 0] = np.maximum(best, 0.0)
    if second and ndb >= 2:
        d[rows, j1] = np.inf
        j2 = d.argmin(axis=1)
        index[:, 1] = j2
        dist2[:, 1] = np.maximum(d[rows, j2], 0.0)
    return MatchTable(index, dist2, reverse)


def _table_for(desc_q, desc_db, table: MatchTable | None, second: bool = True) -> MatchTable:
    if table is None:
        return match_table(desc_q, desc_db, second=second)
    q, db = _pair(desc_q, desc_db)
    _check_table(table, len(q), len(db))
    return table


def _putative_pairs(table: MatchTable, one_to_one: bool) -> np.ndarray:
    nearest = table.index[:, 0]
    keep = table.mutual() if one_to_one else nearest >= 0
    qi = np.flatnonzero(keep).astype(np.int32)
    return np.stack([qi, nearest[qi]], axis=1)


def putative_matches(
    desc_q: np.ndarray,
    desc_db: np.ndarray,
    one_to_one: bool = True,
    *,
    table: MatchTable | None = None,
) -> MatchSet:
    """The set M before filtering: each query descriptor with its nearest database descriptor.

    one_to_one=True keeps mutual nearest neighbours only; False is the thesis's many-to-one M
    (|M| = |V_q|). desc_q (Nq, D), desc_db (Ndb, D).
    """
    table = _table_for(desc_q, desc_db, table, second=False)
    return MatchSet(_putative_pairs(table, one_to_one))
