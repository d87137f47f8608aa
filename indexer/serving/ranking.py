"""From the GV scores of single photos to one score per tree (`rank_trees`).

A surface scores the mean of its best `SURFACE_PHOTOS` photos' GV scores (a surface with fewer
verified photos: the mean of those it has, one photo its own score); a tree scores its best
surface. Why not the best photo alone: under a light change a photo of a known surface verifies
only a few matches with each enrolled photo of it, about what an unrelated photo reaches by
chance against the best of many others; a known surface reaches them with several of its photos,
chance rarely twice (docs/decisions/surface-score.md).

`surfaces_to_complete` names the best surfaces that were verified on fewer photos than they have
enrolled (their other photos were not among the BoW candidates), so that the identifier verifies
those photos too before the surfaces are scored.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from indexer.core.signatures import Signature
from indexer.serving.candidates import CandidateSignature
from indexer.serving.defaults import SURFACE_PHOTOS
from indexer.serving.results import Candidate


@dataclass
class VerifiedPhoto:
    """One enrolled photo after GV against one query photo: its signature, the verified pairs
    (M, 2) int (query keypoint, enrolled keypoint) to draw, its score (verified matches; a fusion:
    both descriptors' counts summed), its BoW cosine with the query and which query photo of the
    request (`query`, 0-based) it was verified against."""

    enrolled: CandidateSignature
    pairs: np.ndarray
    score: int
    similarity: float
    query: int = 0

    def key(self) -> tuple[int, float]:
        return self.score, self.similarity


def _by_surface(photos: Sequence[VerifiedPhoto]) -> dict[int, list[VerifiedPhoto]]:
    """surface id -> its verified photos, best first (score, then BoW similarity)."""
    surfaces: dict[int, list[VerifiedPhoto]] = {}
    for photo in photos:
        surfaces.setdefault(photo.enrolled.surface_id, []).append(photo)
    for group in surfaces.values():
        group.sort(key=lambda p: (-p.score, -p.similarity, p.enrolled.image_id))
    return surfaces


def surface_score(scores: Sequence[float], surface_photos: int = SURFACE_PHOTOS) -> float:
    """The mean of a surface's best `surface_photos` photo scores (fewer photos: of all it has);
    scores: the GV scores of its verified photos, in any order (at least one)."""
    top = sorted(scores, reverse=True)[:surface_photos]
    return float(sum(top)) / len(top)


def surfaces_to_complete(photos: Sequence[VerifiedPhoto], count: int,
                         surface_photos: int = SURFACE_PHOTOS) -> list[int]:
    """The ids of the `count` best surfaces by their best photo (score, then BoW similarity) that
    have fewer than `surface_photos` verified photos: those whose score may still rise once
    their other enrolled photos are verified."""
    surfaces = _by_surface(photos)
    best = sorted(surfaces.items(), key=lambda item: (-item[1][0].score, -item[1][0].similarity, item[0]))
    return [surface_id for surface_id, group in best[:count] if len(group) < surface_photos]


def rank_trees(query: Signature | Sequence[Signature], photos: Sequence[VerifiedPhoto], top_k: int,
               surface_photos: int = SURFACE_PHOTOS) -> list[Candidate]:
    """The best `top_k` trees, ranked by their best surface's score (`surface_score`), then that
    surface's best photo (score, BoW similarity), then tree id. Each answer carries the best photo
    of its best surface: its id, its own score (`image_score`) and its verified matches.

    `query`: the query photo's signature, or the signatures of several photos of one surface
    (`photos` then hold the verified pairs of each query photo with each enrolled photo, each
    pair counted as one photo of its surface: a surface scores the mean of its best two pairs,
    on the one scale of a single photo)."""
    queries = [query] if isinstance(query, Signature) else list(query)
    per_tree: dict[int, tuple[float, VerifiedPhoto]] = {}
    for group in _by_surface(photos).values():
        entry = (surface_score([p.score for p in group], surface_photos), group[0])
        tree_id = group[0].enrolled.tree_id
        current = per_tree.get(tree_id)
        if current is None or (entry[0], *entry[1].key()) > (current[0], *current[1].key()):
            per_tree[tree_id] = entry
    ranked = sorted(per_tree.values(), key=lambda t: (-t[0], -t[1].score, -t[1].similarity,
                                                      t[1].enrolled.tree_id))[:top_k]
    out = []
    for rank, (score, photo) in enumerate(ranked, start=1):
        enrolled, pairs = photo.enrolled, np.asarray(photo.pairs).reshape(-1, 2)
        query_keypoints = queries[photo.query].keypoints
        coords = (np.concatenate([query_keypoints[pairs[:, 0], :2], enrolled.keypoints[pairs[:, 1], :2]],
                                 axis=1).astype(np.float32) if len(pairs) else np.zeros((0, 4), np.float32))
        out.append(Candidate(rank, enrolled.tree_id, enrolled.tree_ref, enrolled.surface_id, enrolled.surface_label,
                             enrolled.image_id, score, photo.similarity, coords, np.asarray(pairs, np.int32),
                             image_score=int(photo.score), query_photo=photo.query))
    return out
