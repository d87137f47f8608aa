"""Scoring two signatures (thesis §2.9): BoW distance, Lowe ratio (LR) and geometric
verification (GV). Used alike by the service, the indexer and the evaluation.

Everything is vectorised over matches (numpy). Descriptor nearest neighbours come from one
float32 GEMM per image pair (the database side augmented with |db_j|², so the GEMM gives squared
l2 distances up to a row constant), a row ``argmin`` and a column ``min`` (for the mutual check).
For 500 × 500 × 128 on the 2-core dev VM, single thread, this measured ≈ 0.9 ms of CPU against
≈ 2.2 ms for ``faiss.knn`` / ``IndexFlatL2`` with k=2 (≈ 4.2 ms with the reverse search the
mutual check needs), so numpy is used (benchmarks/matching.py prints the comparison).

Conventions
-----------
- Distances are squared l2 (``dist2``) throughout; ties go to the lowest index (``argmin``).
- Lowe ratio: Lowe (2004) and OpenCV's usual ``m.distance < 0.8 * n.distance`` compare plain
  (not squared) l2 distances; the thesis uses ratio 0.8 without saying more, so the test is
  ``d1 / d2 < ratio`` on plain distances, computed as ``d1² < ratio² · d2²``.
- GV (figure 2.8): the putative set M gives each query descriptor its nearest database descriptor.
  A match (i, j) ∈ M is accepted when at least ``ceil(rho * alpha)`` (5 for 0.33 · 15) of the
  ``alpha`` spatial nearest neighbours of keypoint i in the query image are matched, in M, to one
  of the ``alpha`` spatial nearest neighbours of keypoint j in the database image. Neighbours
  exclude the keypoint itself and use (x, y) only.
- ``one_to_one=True`` (default, our deviation from the thesis): M keeps only *mutual* nearest
  neighbours. The thesis's many-to-one M lets a database photo with few keypoints absorb every
  query descriptor: with 25 keypoints, the 15 spatial neighbours of any of them are 60 % of that
  image, so random matches pass the ρ test and the photo scores ≈ |V_q| against every query
  (measured: P@1 from 1.00 to 0.05 on 20 surfaces). With mutual matches such a photo can score at
  most its own keypoint count. ``one_to_one=False`` reproduces the thesis.
- Images with ≤ alpha keypoints: neighbour lists are truncated to the keypoints that exist, but
  the acceptance count stays ``ceil(rho * alpha)``, so a small image is never made easier to
  match; an image with ≤ ``ceil(rho * alpha)`` keypoints cannot have an accepted match.
- Lowe ratio with fewer than 2 database descriptors is undefined (no second neighbour): no match.
"""

from __future__ import annotations

import math
from concurrent.futures import Executor
from dataclasses import dataclass, field

import cv2
import numpy as np

# Rows of the pairwise spatial distance matrix handled at once (bounds memory for large N).
_SPATIAL_BLOCK_ELEMENTS = 1 << 22


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class MatchSet:
    """Matches between a query and a database image.

    pairs (M, 2) int32: [query keypoint index, database keypoint index], sorted by query index.
    score: the number of matches (the thesis's score g for LR and GV).
    """

    pairs: np.ndarray
    score: int = field(default=-1)

    def __post_init__(self) -> None:
        pairs = np.asarray(self.pairs)
        if pairs.size == 0:
            pairs = np.zeros((0, 2), np.int32)
        if pairs.ndim != 2 or pairs.shape[1] != 2:
            raise ValueError(f"MatchSet pairs must be (M, 2); got shape {pairs.shape}")
        if not np.issubdtype(pairs.dtype, np.integer):
            raise ValueError(f"MatchSet pairs must be integers; got {pairs.dtype}")
        if len(pairs) and pairs.min() < 0:
            raise ValueError("MatchSet pairs must be non-negative indices")
        pairs = np.ascontiguousarray(pairs, dtype=np.int32)
        pairs.setflags(write=False)
        object.__setattr__(self, "pairs", pairs)
        if self.score == -1:
            object.__setattr__(self, "score", len(pairs))
        elif int(self.score) != len(pairs):
            raise ValueError(f"MatchSet score {self.score} differs from its {len(pairs)} pairs")
        object.__setattr__(self, "score", int(self.score))

    @classmethod
    def empty(cls) -> MatchSet:
        return cls(np.zeros((0, 2), np.int32))

    def __len__(self) -> int:
        return self.score

    @property
    def query_indices(self) -> np.ndarray:
        """(M,) int32 query keypoint indices."""
        return self.pairs[:, 0]

    @property
    def database_indices(self) -> np.ndarray:
        """(M,) int32 database keypoint indices."""
        return self.pairs[:, 1]

    def to_lists(self) -> list[list[int]]:
        """Pairs as plain [[query, database], ...] for JSON."""
        return self.pairs.tolist()

    def to_json(self) -> dict:
        return {"pairs": self.to_lists(), "score": self.score}

    @classmethod
    def from_json(cls, data: dict) -> MatchSet:
        pairs = np.asarray(data.get("pairs", []), dtype=np.int64).reshape(-1, 2)
        return cls(pairs, int(data.get("score", len(pairs))))


@dataclass(frozen=True)
class MatchTable:
    """Descriptor nearest neighbours between one query and one database image (one GEMM).

    index (Nq, 2) int32: nearest and second-nearest database descriptor (-1 where absent).
    dist2 (Nq, 2) float32: their squared l2 distances (inf where absent).
    reverse (Ndb,) int32: for a database descriptor j, the query descriptor i with which it is a
    *mutual* nearest pair (d[i, j] the minimum of its row and of its column; one i per j, the
    lowest), -1 where j has none. That is all the mutual check reads, and is cheaper than a full
    reverse search (a column min instead of a column argmin).
    """

    index: np.ndarray
    dist2: np.ndarray
    reverse: np.ndarray

    @property
    def n_query(self) -> int:
        return len(self.index)

    @property
    def n_database(self) -> int:
        return len(self.reverse)

    def mutual(self) -> np.ndarray:
        """(Nq,) bool: query descriptor and its nearest database descriptor choose each other."""
        nearest = self.index[:, 0]
        ok = nearest >= 0
        out = np.zeros(self.n_query, bool)
        out[ok] = self.reverse[nearest[ok]] == np.flatnonzero(ok)
        return out


# --------------------------------------------------------------------------- validation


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


# --------------------------------------------------------------------------- BoW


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


# --------------------------------------------------------------------------- descriptor NN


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


def lowe_ratio(
    desc_q: np.ndarray,
    desc_db: np.ndarray,
    ratio: float = 0.8,
    *,
    one_to_one: bool = False,
    table: MatchTable | None = None,
) -> MatchSet:
    """Lowe ratio test: keep (i, nn1(i)) when d1 / d2 < ratio on plain l2 distances.

    desc_q (Nq, D), desc_db (Ndb, D). The thesis's LR is many-to-one (default);
    one_to_one=True additionally requires the match to be mutual. Fewer than 2 database
    descriptors: no second neighbour, so no match.
    """
    if not (0.0 < float(ratio) <= 1.0):
        raise ValueError(f"ratio must be in (0, 1]; got {ratio!r}")
    table = _table_for(desc_q, desc_db, table)
    if table.n_database < 2 or table.n_query == 0:
        return MatchSet.empty()
    d1, d2 = table.dist2[:, 0], table.dist2[:, 1]
    keep = (d1 < np.float32(float(ratio) ** 2) * d2) & (table.index[:, 1] >= 0)  # no 2nd neighbour: no test
    if one_to_one:
        keep &= table.mutual()
    qi = np.flatnonzero(keep).astype(np.int32)
    return MatchSet(np.stack([qi, table.index[qi, 0]], axis=1))


# --------------------------------------------------------------------------- GV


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
    block = max(1, _SPATIAL_BLOCK_ELEMENTS // n)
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
    block = max(1, _SPATIAL_BLOCK_ELEMENTS // max(n_db, 1))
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


# ------------------------------------------------------------- one similarity over the whole photo

# RANSAC draws (2 matches each) of the similarity fit; its random generator is seeded per call,
# so that one pair of signatures always gets the same answer.
SIMILARITY_ITERATIONS = 2000
SIMILARITY_CONFIDENCE = 0.999


def keypoint_extent(keypoints: np.ndarray) -> float:
    """The longer side of the bounding box of keypoints (N, 4) or (N, 2), in their pixels (0 for
    fewer than 2): the size a relative tolerance of `similarity_check` is measured against."""
    xy = np.asarray(keypoints, np.float64).reshape(len(keypoints), -1)[:, :2]
    return float(np.ptp(xy, axis=0).max()) if len(xy) >= 2 else 0.0


def unique_pairs(pairs: np.ndarray, n_db: int) -> np.ndarray:
    """The distinct rows of `pairs` (P, 2) (query index, database index < n_db), in the order
    `np.unique(axis=0)` gives, as (U, 2) int32; one int64 key a pair, several times faster."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int32)
    keys = np.unique(pairs[:, 0] * int(n_db) + pairs[:, 1])
    return np.stack([keys // n_db, keys % n_db], axis=1).astype(np.int32)


def similarity_check(kp_q: np.ndarray, kp_db: np.ndarray, verified: np.ndarray, putative: np.ndarray,
                     tolerance: float) -> MatchSet:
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
    Returns the kept putative pairs (sorted, unique); empty when fewer than 2 matches are verified.
    """
    xy_q = _keypoints("kp_q", kp_q)
    xy_db = _keypoints("kp_db", kp_db)
    verified = np.asarray(verified, np.int64).reshape(-1, 2)
    putative = np.asarray(putative, np.int64).reshape(-1, 2)
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a number > 0, got {tolerance!r}")
    for name, pairs in (("verified", verified), ("putative", putative)):
        if len(pairs) and (pairs.min() < 0 or pairs[:, 0].max() >= len(xy_q) or pairs[:, 1].max() >= len(xy_db)):
            raise ValueError(f"{name} pairs hold keypoint indices outside the images")
    if len(verified) < 2 or len(putative) == 0:
        return MatchSet.empty()
    limit = float(tolerance) * keypoint_extent(xy_db)
    if limit <= 0:
        return MatchSet.empty()
    cv2.setRNGSeed(0)
    transform, _ = cv2.estimateAffinePartial2D(
        xy_q[verified[:, 0]].astype(np.float32), xy_db[verified[:, 1]].astype(np.float32), method=cv2.RANSAC,
        ransacReprojThreshold=limit, maxIters=SIMILARITY_ITERATIONS, confidence=SIMILARITY_CONFIDENCE)
    if transform is None:
        return MatchSet.empty()
    pairs = unique_pairs(putative, len(xy_db))
    mapped = xy_q[pairs[:, 0]].astype(np.float64) @ transform[:, :2].T + transform[:, 2]
    near = np.linalg.norm(mapped - xy_db[pairs[:, 1]], axis=1) <= limit
    return MatchSet(pairs[near])


# ------------------------------------------------------------- one query against many images


def _mutual_pairs_chunk(q_aug: np.ndarray, half_qn: np.ndarray, group: list[np.ndarray]) -> list[np.ndarray]:
    """Mutual nearest-neighbour pairs of one query against a few images (one GEMM).

    q_aug (Nq, D + 1) = [q, -1]; group: (Ndb_c, D) arrays (any real dtype, cast to float32 while
    stacked). Returns per image (M_c, 2)
    int32 (query index, database index), query indices ascending.
    """
    nq = len(q_aug)
    sizes = [len(d) for d in group]
    total = sum(sizes)
    if nq == 0 or total == 0:
        return [np.zeros((0, 2), np.int32) for _ in group]
    stacked = np.empty((total, q_aug.shape[1]), np.float32)
    np.concatenate(group, axis=0, out=stacked[:, :-1])
    stacked[:, -1] = 0.5 * np.einsum("ij,ij->i", stacked[:, :-1], stacked[:, :-1])
    # score[i, j] = q_i·d_j − |d_j|²/2 = −(|q_i − d_j|² − |q_i|²)/2: per row, argmax = nearest d_j.
    score = q_aug @ stacked.T
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    nearest = []
    for start, n in zip(starts, sizes):
        nearest.append(score[:, start:start + n].argmax(axis=1) + start if n else None)
    # score[i, j] − |q_i|²/2 (+ the column constant |d_j|²/2) = −|q_i − d_j|²/2: per column, max = nearest q_i.
    score -= half_qn[:, None]
    column_best = score.max(axis=0)
    rows = np.arange(nq)
    out = []
    for start, n, j in zip(starts, sizes, nearest):
        if not n:
            out.append(np.zeros((0, 2), np.int32))
            continue
        mutual = np.flatnonzero(score[rows, j] >= column_best[j])
        columns = j[mutual]
        # several query rows tied at a column's best: the lowest row is its reverse neighbour
        _, first = np.unique(columns, return_index=True)
        keep = np.sort(mutual[first])
        out.append(np.stack([keep, j[keep] - start], axis=1).astype(np.int32))
    return out


def batched_geometric_verification(kp_q: np.ndarray, desc_q: np.ndarray, neighbours_q: np.ndarray,
                                   databases: list[tuple[np.ndarray, np.ndarray]], alpha: int = 15,
                                   rho: float = 0.33, max_columns: int = 8192,
                                   executor: Executor | None = None,
                                   putative: list[np.ndarray] | None = None) -> list[np.ndarray]:
    """GV (one-to-one) of one query against many images, vectorised over all of them.

    The same decision as `indexer.core.matching.geometric_verification(..., one_to_one=True)` (mutual
    nearest neighbours in squared l2, ties to the lowest index; a match is kept when at least
    ceil(ρ·α) of the query keypoint's α spatial neighbours are matched to one of the database
    keypoint's α spatial neighbours), computed with one GEMM per group of images (≈ max_columns
    database descriptors) and one support check over every putative match of every image;
    tests/indexer/serving/test_identifier.py checks the two agree (with and without an executor). Used by the
    service's rerank over the 200 BoW candidates.

    With `executor` (threads), the groups' GEMMs and nearest-neighbour passes run on it, each
    with the BLAS threads of the caller's limit: numpy lets go of the GIL there, so a lone query
    uses every core without OpenBLAS's own threads, which spin against each other on a shared
    CPU (docs/decisions/blas-threads.md). The result does not depend on it.

    kp_q (Nq, 4), desc_q (Nq, D), neighbours_q (Nq, a) from `matching.spatial_neighbours`;
    databases: per image (descriptors (Ndb, D), neighbours (Ndb, a_db)). Returns per image the
    accepted pairs (M, 2) int32 (query index, database index). With `putative` (an empty list),
    each image's mutual nearest-neighbour pairs (before the check) are appended to it, in order
    (what `similarity_check` counts).
    """
    need = max(1, math.ceil(float(rho) * int(alpha) - 1e-9))
    q = np.ascontiguousarray(desc_q, np.float32)
    nq = len(q)
    results: list[np.ndarray] = [np.zeros((0, 2), np.int32) for _ in databases]
    if nq == 0 or not databases or neighbours_q.shape[1] < need:
        if putative is not None:
            putative.extend(np.zeros((0, 2), np.int32) for _ in databases)
        return results
    q_aug = np.empty((nq, q.shape[1] + 1), np.float32)
    q_aug[:, :-1] = q
    q_aug[:, -1] = -1.0
    half_qn = 0.5 * np.einsum("ij,ij->i", q, q)
    eligible = [c for c, (d, nb) in enumerate(databases) if len(d) and nb.shape[1] >= need]
    pairs: list[np.ndarray] = [np.zeros((0, 2), np.int32)] * len(databases)
    groups: list[list[int]] = []
    group: list[int] = []
    columns = 0
    for position, c in enumerate(eligible):
        group.append(c)
        columns += len(databases[c][0])
        if columns >= max_columns or position == len(eligible) - 1:
            groups.append(group)
            group, columns = [], 0

    def chunk(members: list[int]) -> list[np.ndarray]:
        return _mutual_pairs_chunk(q_aug, half_qn, [databases[g][0] for g in members])

    found_per_group = executor.map(chunk, groups) if executor is not None and len(groups) > 1 else map(chunk, groups)
    for members, found in zip(groups, found_per_group):
        for g, p in zip(members, found):
            pairs[g] = p
    if putative is not None:
        putative.extend(pairs)
    # One support check over every putative match of every image.
    counts = np.array([len(p) for p in pairs], np.int64)
    if counts.sum() == 0:
        return results
    width = max(nb.shape[1] for _, nb in databases)
    owner = np.repeat(np.arange(len(databases)), counts)
    all_pairs = np.concatenate(pairs)
    # matched_to[c, i]: database keypoint that query keypoint i matches in image c (-1: none)
    matched_to = np.full((len(databases), nq), -1, np.int32)
    matched_to[owner, all_pairs[:, 0]] = all_pairs[:, 1]
    offsets = np.concatenate([[0], np.cumsum([len(d) for d, _ in databases])[:-1]])
    db_neighbours = np.full((sum(len(d) for d, _ in databases), width), -2, np.int32)  # -2: no neighbour
    for c, (d, nb) in enumerate(databases):
        if counts[c]:
            db_neighbours[offsets[c]:offsets[c] + len(d), :nb.shape[1]] = nb
    mapped = matched_to[owner[:, None], neighbours_q[all_pairs[:, 0]]]  # (P, a): -1 = unmatched
    around = db_neighbours[offsets[owner] + all_pairs[:, 1]]  # (P, width)
    support = (mapped[:, :, None] == around[:, None, :]).any(axis=2).sum(axis=1)
    accepted = support >= need
    ends = np.cumsum(counts)
    for c in range(len(databases)):
        if counts[c]:
            lo, hi = ends[c] - counts[c], ends[c]
            results[c] = all_pairs[lo:hi][accepted[lo:hi]]
    return results
