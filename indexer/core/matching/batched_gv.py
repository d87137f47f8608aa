"""GV (one-to-one) of one query against many photos at once, the service's rerank."""

from __future__ import annotations

import math
from concurrent.futures import Executor

import numpy as np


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
    groups = _groups(eligible, [len(d) for d, _ in databases], max_columns)

    def chunk(members: list[int]) -> list[np.ndarray]:
        return _mutual_pairs_chunk(q_aug, half_qn, [databases[g][0] for g in members])

    found_per_group = executor.map(chunk, groups) if executor is not None and len(groups) > 1 else map(chunk, groups)
    for members, found in zip(groups, found_per_group):
        for g, p in zip(members, found):
            pairs[g] = p
    if putative is not None:
        putative.extend(pairs)
    counts = np.array([len(p) for p in pairs], np.int64)
    if counts.sum() == 0:
        return results
    accepted = _supported(neighbours_q, databases, pairs, counts, nq, need)
    ends = np.cumsum(counts)
    for c in range(len(databases)):
        if counts[c]:
            lo, hi = ends[c] - counts[c], ends[c]
            results[c] = pairs[c][accepted[lo:hi]]
    return results


def _groups(eligible: list[int], sizes: list[int], max_columns: int) -> list[list[int]]:
    """The eligible images in order, cut into groups of about `max_columns` database descriptors
    (sizes: descriptors per image), one GEMM a group."""
    groups: list[list[int]] = []
    group: list[int] = []
    columns = 0
    for position, c in enumerate(eligible):
        group.append(c)
        columns += sizes[c]
        if columns >= max_columns or position == len(eligible) - 1:
            groups.append(group)
            group, columns = [], 0
    return groups


def _supported(neighbours_q: np.ndarray, databases: list[tuple[np.ndarray, np.ndarray]], pairs: list[np.ndarray],
               counts: np.ndarray, nq: int, need: int) -> np.ndarray:
    """One support check over every putative match of every image: pairs per image (M_c, 2),
    counts (C,) their lengths; returns (P,) bool over all images' pairs concatenated in order,
    True where at least `need` of the query keypoint's neighbours match a neighbour of its match."""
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
    return support >= need
