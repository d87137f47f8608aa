"""What an identification answers: the ranked trees (`Candidate`), the whole `IdentifyResult`, and
the `StageTimer` that times its stages."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Candidate:
    """One ranked tree: its score, its best surface's best photo and the verified matches with it.

    matches (M, 4) float32 rows (x_query, y_query, x_image, y_image): pixel coordinates of each
    verified match in the query photo and in the enrolled photo (their own pixel frames);
    pairs (M, 2) int32: the matched keypoints' indices (query signature, enrolled signature).
    image_score: that photo's GV score, its verified matches (the thesis's GV score g; for a
    fusion, the sum of both descriptors' verified counts, the matches the distinct pairs of both,
    M ≤ image_score). score: the tree's, what the decision compares: the mean image score of its
    best surface's best two photos (`indexer.serving.ranking`; one photo: its image score).
    """

    rank: int
    tree_id: int
    tree_ref: str
    surface_id: int
    surface_label: str
    image_id: int
    score: float
    bow_similarity: float
    matches: np.ndarray = field(repr=False)
    pairs: np.ndarray | None = field(default=None, repr=False)  # (M, 2) int32 keypoint indices
    image_score: int | None = None  # None: the score is the image's own (int(score))
    query_photo: int = 0  # which photo of the request `matches` lie in (0-based)

    def to_dict(self, include_matches: bool = True) -> dict[str, Any]:
        """The JSON form (the API's candidate, the identification log's without matches)."""
        out: dict[str, Any] = {
            "rank": self.rank, "tree_id": self.tree_id, "tree_ref": self.tree_ref,
            "surface_id": self.surface_id, "surface_label": self.surface_label,
            "image_id": self.image_id, "score": round(float(self.score), 3),
            "image_score": int(self.score if self.image_score is None else self.image_score),
            "bow_similarity": round(float(self.bow_similarity), 6),
            "verified_matches": int(len(self.matches)),
            "query_photo": int(self.query_photo),
        }
        if include_matches:
            pairs = self.pairs if self.pairs is not None else np.full((len(self.matches), 2), -1)
            out["matches"] = [
                {"query": [round(float(r[0]), 2), round(float(r[1]), 2)],
                 "image": [round(float(r[2]), 2), round(float(r[3]), 2)],
                 "query_keypoint": int(p[0]), "image_keypoint": int(p[1])}
                for r, p in zip(self.matches, pairs)
            ]
        return out


@dataclass
class IdentifyResult:
    """The answer to one query.

    novel: the best tree's GV score is below `threshold` (or there is no candidate at all).
    ambiguous: not novel, but the second-best other tree is less than `min_margin` behind the
    best (margin = best − second, None without candidates): no single tree is the answer.
    candidates: up to top_k trees, best first (both top trees when ambiguous). timings_ms: milliseconds per stage
    (decode, signature, geo_filter, bow_search or votes (the pre-filter), load, gv, aggregate, total).
    admissible_images: images the geographic filter allowed (None without lat/lon).
    searched: BoW candidates verified. query_keypoints: keypoints found in the query.
    photos: per query photo of the request, {"keypoints", "width", "height"} and its measures
    (`photo_checks.PhotoMeasures`: sharpness, brightness, clipped, coverage); one for a single
    photo; `query_keypoints` / `query_size` are the first photo's.
    """

    novel: bool
    threshold: float
    threshold_source: str
    candidates: list[Candidate]
    timings_ms: dict[str, float]
    query_keypoints: int
    query_size: tuple[int, int]
    searched: int
    admissible_images: int | None
    descriptor_model: str
    ambiguous: bool = False
    margin: float | None = None
    min_margin: float | None = None
    identification_id: int | None = None  # the identification log row, once logged
    photos: list[dict[str, float]] = field(default_factory=list)

    @property
    def best(self) -> Candidate | None:
        return self.candidates[0] if self.candidates else None

    def to_dict(self, include_matches: bool = True) -> dict[str, Any]:
        """The JSON form (the API's answer; without matches, the identification log's record)."""
        return {
            "novel": self.novel,
            "ambiguous": self.ambiguous,
            "margin": self.margin,
            "min_margin": self.min_margin,
            "threshold": self.threshold,
            "threshold_source": self.threshold_source,
            "descriptor_model": self.descriptor_model,
            "query": {"keypoints": self.query_keypoints, "width": self.query_size[0],
                      "height": self.query_size[1]},
            "photos": self.photos or [{"keypoints": self.query_keypoints, "width": self.query_size[0],
                                       "height": self.query_size[1]}],
            "searched": self.searched,
            "admissible_images": self.admissible_images,
            "candidates": [c.to_dict(include_matches) for c in self.candidates],
            "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()},
        }


class StageTimer:
    """Milliseconds per stage of one query, each from the end of the previous one (a stage met
    again, for another photo of the request, adds up)."""

    def __init__(self) -> None:
        self.timings: dict[str, float] = {}
        self._start = self._tick = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + (now - self._tick) * 1e3
        self._tick = now

    def total(self) -> float:
        self.timings["total"] = (time.perf_counter() - self._start) * 1e3
        return self.timings["total"]
