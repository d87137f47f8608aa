"""Geometric verification (thesis §2.9, figure 2.8) of one pair of photos: the neighbourhood
check of one putative set (`geometric_verification`) or of the union of several descriptors'
sets on the same keypoints (`verify_match_union`)."""

from __future__ import annotations

import numpy as np

from indexer.core.matching import spatial
from indexer.core.matching.nearest import _putative_pairs, _table_for
from indexer.core.matching.results import MatchSet, MatchTable
from indexer.core.matching.spatial import _neighbours_for
from indexer.core.matching.validation import _check_table, _gv_parameters, _keypoints, _pair


def geometric_verification(
    kp_q: np.ndarray,
    desc_q: np.ndarray,
    kp_db: np.ndarray,
    desc_db: np.ndarray,
    alpha: int = 15,
    rho: float = 0.33,
    one_to_one: bool = True,
    *,
    table: MatchTable | None = None,
    neighbours_q: np.ndarray | None = None,
    neighbours_db: np.ndarray | None = None,
) -> MatchSet:
    """Neighbourhood-consistency check of the putative matches (thesis §2.9, figure 2.8).

    kp_q (Nq, 4), desc_q (Nq, D), kp_db (Ndb, 4), desc_db (Ndb, D) -> accepted MatchSet.
    A putative match (i, j) is kept when at least ceil(rho·alpha) of the alpha spatial
    neighbours of i (query) are matched in M to one of the alpha spatial neighbours of j
    (database). Precomputed ``table`` (`match_table`) and ``neighbours_q`` / ``neighbours_db``
    (`spatial_neighbours`) skip their computation. See the module notes for one_to_one.
    """
    need = _gv_parameters(alpha, rho)
    q, db = _pair(desc_q, desc_db)
    xy_q = _keypoints("kp_q", kp_q, len(q))
    xy_db = _keypoints("kp_db", kp_db, len(db))
    nb_q = _neighbours_for("neighbours_q", neighbours_q, xy_q, alpha)
    nb_db = _neighbours_for("neighbours_db", neighbours_db, xy_db, alpha)
    if need > nb_q.shape[1] or need > nb_db.shape[1]:
        if table is not None:
            _check_table(table, len(q), len(db))
        return MatchSet.empty()  # too few keypoints for any match to reach ceil(rho·alpha)
    table = _table_for(q, db, table, second=False)
    pairs = _putative_pairs(table, one_to_one)
    if len(pairs) == 0:
        return MatchSet.empty()
    matched_to = np.full(len(q), -1, np.int32)  # query keypoint -> its database match in M
    matched_to[pairs[:, 0]] = pairs[:, 1]
    support = _support(pairs, matched_to, nb_q, nb_db, len(db))
    return MatchSet(pairs[support >= need])


def _support(pairs: np.ndarray, matched_to: np.ndarray, nb_q: np.ndarray, nb_db: np.ndarray, n_db: int) -> np.ndarray:
    """For each match (i, j): how many spatial neighbours of i are matched to a neighbour of j.

    pairs (M, 2), matched_to (Nq,) or, where a query keypoint may have several matches (the union
    of several descriptors' matches), (Nq, w), -1 = unmatched; nb_q (Nq, aq), nb_db (Ndb, ad)
    -> (M,) int. Membership goes through a boolean row "is a neighbour of j" per match, built in
    blocks of matches so that memory stays bounded (block · Ndb booleans).
    """
    wide = matched_to.ndim == 2
    support = np.empty(len(pairs), np.int64)
    block = max(1, spatial.BLOCK_ELEMENTS // max(n_db, 1))
    for start in range(0, len(pairs), block):  # blocks of matches (one block for 500 keypoints)
        chunk = pairs[start : start + block]
        rows = np.arange(len(chunk))
        neighbour_of_j = np.zeros((len(chunk), n_db), bool)
        neighbour_of_j[rows[:, None], nb_db[chunk[:, 1]]] = True
        mapped = matched_to[nb_q[chunk[:, 0]]]  # (m, aq) or (m, aq, w): where each query neighbour went
        at = rows[:, None, None] if wide else rows[:, None]
        inside = neighbour_of_j[at, np.maximum(mapped, 0)] & (mapped >= 0)
        support[start : start + len(chunk)] = (inside.any(axis=2) if wide else inside).sum(axis=1)
    return support


def verify_match_union(
    kp_q: np.ndarray,
    kp_db: np.ndarray,
    pair_sets: list[np.ndarray],
    alpha: int = 15,
    rho: float = 0.33,
    *,
    neighbours_q: np.ndarray | None = None,
    neighbours_db: np.ndarray | None = None,
) -> MatchSet:
    """GV's neighbourhood check on the union of several putative sets on the same keypoints.

    For two descriptors of one detection (SIFT and DeepBark of the same keypoints): each gives its
    mutual matches (`putative_matches(...).pairs`), and the union M is verified at once, so a match
    found by one descriptor can be supported by matches found by the other. kp_q (Nq, 4),
    kp_db (Ndb, 4); pair_sets: (M_k, 2) int arrays (query keypoint, database keypoint); a pair in
    several sets counts once. A query keypoint may have more than one database match in M; a match
    (i, j) is kept when at least ceil(rho·alpha) of the alpha spatial neighbours of i have a match
    in M to one of the alpha spatial neighbours of j. With one set this is `geometric_verification`
    on that set; every match a single set accepts the union accepts too (M only grows).
    Returns the accepted MatchSet, pairs sorted by (query, database).
    """
    need = _gv_parameters(alpha, rho)
    xy_q = _keypoints("kp_q", kp_q)
    xy_db = _keypoints("kp_db", kp_db)
    nb_q = _neighbours_for("neighbours_q", neighbours_q, xy_q, alpha)
    nb_db = _neighbours_for("neighbours_db", neighbours_db, xy_db, alpha)
    arrays = [np.asarray(p, dtype=np.int64).reshape(-1, 2) for p in pair_sets]
    pairs = np.unique(np.concatenate(arrays), axis=0) if arrays else np.zeros((0, 2), np.int64)
    if len(pairs) and (pairs.min() < 0 or pairs[:, 0].max() >= len(xy_q) or pairs[:, 1].max() >= len(xy_db)):
        raise ValueError("pair_sets hold keypoint indices outside the images")
    if len(pairs) == 0 or need > nb_q.shape[1] or need > nb_db.shape[1]:
        return MatchSet.empty()
    counts = np.bincount(pairs[:, 0], minlength=len(xy_q))
    starts = np.cumsum(counts) - counts
    slot = np.arange(len(pairs)) - starts[pairs[:, 0]]  # rank of a pair among its query keypoint's
    matched_to = np.full((len(xy_q), int(counts.max())), -1, np.int64)  # (Nq, w): -1 = no match
    matched_to[pairs[:, 0], slot] = pairs[:, 1]
    support = _support(pairs, matched_to, nb_q, nb_db, len(xy_db))
    return MatchSet(pairs[support >= need])
