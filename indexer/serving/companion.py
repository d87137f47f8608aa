"""What a fusion's companion (the learned descriptor beside SIFT) does in one identification, and
what it costs (docs/decisions/companion-cost.md).

`CompanionPlan` holds the three levers a service sets:

- ``keypoints``: the companion describes only the query's strongest that many keypoints (the
  signature's keypoints come in order of decreasing DoG response); enrolled photos keep every
  keypoint's companion descriptor, so nothing is re-indexed;
- ``shortlist``: the companion's GV runs only on the candidates SIFT's GV verified best (that
  many), not on every pre-filter candidate;
- ``thread``: the companion's patches and network run on a thread of their own while SIFT's
  pre-filter and GV run (onnxruntime and OpenCV let go of the GIL).

`companion_gv` adds the companion's verified matches to SIFT's on the shortlist. A photo's score
is then what the similarity check keeps of the union of both descriptors' matches, as before.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from indexer.core.matching import spatial_neighbours, unique_pairs
from indexer.core.signatures import Signature
from indexer.serving.candidates import CandidateSignature
from indexer.serving.defaults import COMPANION_KEYPOINTS, COMPANION_SHORTLIST, COMPANION_THREAD


@dataclass(frozen=True)
class CompanionPlan:
    """keypoints: query keypoints the companion describes (None: all); shortlist: candidates its
    GV verifies, SIFT's best by verified matches (None: every candidate); thread: describe it
    beside SIFT's search. `record()` is what a calibration stores: the first two change scores."""

    keypoints: int | None = None
    shortlist: int | None = None
    thread: bool = False

    def __post_init__(self) -> None:
        for name in ("keypoints", "shortlist"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
                raise ValueError(f"companion {name} must be a positive integer or None, got {value!r}")

    def record(self) -> dict[str, int] | None:
        """{"keypoints", "shortlist"} where they limit the companion; None for the full companion
        (what every calibration before the levers was made with)."""
        limits = {k: int(v) for k, v in (("keypoints", self.keypoints), ("shortlist", self.shortlist)) if v is not None}
        return limits or None


# What a service's companion does by default (the figures: docs/decisions/companion-cost.md).
COMPANION_PLAN = CompanionPlan(COMPANION_KEYPOINTS, COMPANION_SHORTLIST, COMPANION_THREAD)


class CompanionSettings(Protocol):
    """What a step reads of the service's settings object (`app.settings.Settings`)."""

    companion_keypoints: int | None
    companion_shortlist: int | None
    companion_thread: bool


def companion_plan_of(settings: CompanionSettings | None) -> CompanionPlan:
    """The companion plan the service runs under `settings` (None: the service's default), so that
    a calibration made from the command line applies to the service of those settings."""
    if settings is None:
        return COMPANION_PLAN
    return CompanionPlan(settings.companion_keypoints, settings.companion_shortlist, settings.companion_thread)


def companion_status(plan: CompanionPlan, companion_model: str | None) -> dict[str, Any] | None:
    """For /readyz: the plan of a served companion (None without one)."""
    if companion_model is None:
        return None
    return {"keypoints": plan.keypoints, "shortlist": plan.shortlist, "thread": plan.thread}


def companion_record_applies(recorded: Any, plan: CompanionPlan | None) -> bool:
    """Whether a calibration's recorded companion limits (`CompanionPlan.record`, None: the full
    companion or none) are those of `plan` (None: no companion)."""
    wanted = None if plan is None else plan.record()
    return (recorded or None) == wanted


def resolved(companion: Signature | Future | None) -> Signature | None:
    """The companion signature, waiting for it when it is still being described on its thread."""
    return companion.result() if isinstance(companion, Future) else companion


def strongest(companion: Signature, keypoints: int | None) -> Signature:
    """The companion signature of its first (strongest) `keypoints` keypoints (None: as it is): a
    caller that described every keypoint (`Identifier.search_signature`) is scored as the plan says."""
    if keypoints is None or len(companion.descriptors) <= keypoints:
        return companion
    return Signature(companion.keypoints[:keypoints], companion.descriptors[:keypoints], None,
                     companion.descriptor_model)


def shortlist(scores: list[int], size: int | None) -> list[int]:
    """Indexes of the `size` best of `scores` (n,) (SIFT's verified counts, in pre-filter order:
    ties keep that order); all of them when `size` is None."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    return order if size is None else order[:size]


def companion_gv(signature: Signature, companion: Signature, query_neighbours: np.ndarray,
                 enrolled: list[CandidateSignature], rows: dict[int, CandidateSignature],
                 neighbours: list[np.ndarray], verified: list[np.ndarray], putative: list[np.ndarray],
                 chosen: list[int], alpha: int, gv: Callable[..., list[np.ndarray]]
                 ) -> tuple[list[np.ndarray], list[int], list[np.ndarray]]:
    """GV of the companion's descriptors on the `chosen` candidates (indexes into `enrolled`),
    against their companion `rows` (same keypoints and neighbours): (pairs: the union of both
    descriptors' verified pairs (M, 2); scores: both verified counts summed; the union of both
    descriptors' mutual pairs). The companion may describe only the query's first n keypoints
    (n ≤ N): its GV then runs on those n and their own spatial neighbours, and its pairs index
    the same keypoints. A candidate without a companion row (enrolled before the companion was
    served: `barkid index reindex`) keeps SIFT's alone. `alpha`: GV's α; `gv`: GV with the identifier's α, ρ and
    threads (`batched_geometric_verification` partially applied)."""
    n = len(companion.descriptors)
    keypoints = signature.keypoints[:n]
    own = query_neighbours if n == len(signature.keypoints) else spatial_neighbours(keypoints, alpha)
    present = [i for i in chosen if enrolled[i].image_id in rows
               and np.array_equal(rows[enrolled[i].image_id].keypoints, enrolled[i].keypoints)]
    mutual: list[np.ndarray] = []
    second = gv(keypoints, companion.descriptors, own,
                [(rows[enrolled[i].image_id].descriptors, neighbours[i]) for i in present], putative=mutual)
    pairs, scores, union = list(verified), [len(p) for p in verified], list(putative)
    for i, extra, more in zip(present, second, mutual):
        scores[i] += len(extra)
        n_db = len(enrolled[i].keypoints)
        if len(extra):
            pairs[i] = unique_pairs(np.concatenate([verified[i].reshape(-1, 2), extra.reshape(-1, 2)]), n_db)
        if len(more):
            union[i] = unique_pairs(np.concatenate([putative[i].reshape(-1, 2), more.reshape(-1, 2)]), n_db)
    return pairs, scores, union
