"""The threshold recalibrated from the gallery itself: impostor scores of enrolled photos.

Chance GV scores rise with the number of look-alike photos a query meets, so a threshold
calibrated on a gallery of n photos goes stale as the gallery grows (`thresholds.STALE_GROWTH`).
A registry has no never-enrolled photos at hand, but every enrolled photo is one for the trees
it does not show: queried against the gallery with its own tree left out of the search (the
service's own pre-filter, GV, vote check, ranking: `Identifier.search_signatures`), its best
tree's score is an impostor score at today's gallery size. A bounded sample (one photo per tree,
trees drawn at random) gives the impostor tail; the threshold is placed above it for the
recorded false-accept target as `barkid calibrate` places it (`threshold_from_scores`), with
the positives of the validation-set record when it kept them.

Precedence (docs/decisions/gallery-recalibration.md): a validation-set calibration
(`barkid calibrate`, or a model upgrade's) is the base. ``raise`` (the default) lets the
gallery's impostors move the threshold and the tree margin only upward from it (or from the
defaults when there is none): a gallery never lowers what genuine held-out photos justified.
``replace`` serves the gallery's own fit. The base travels inside the new record (``validation``),
so each later recalibration starts again from it, never from the previous gallery fit.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from sqlalchemy import select

from indexer.core.files import write_durable
from indexer.core.imageio import ImageError, decode_image, photo_size
from indexer.core.matching import spatial_neighbours
from indexer.pipeline.calibrate import (
    DEFAULT_TARGET_FAR,
    VALIDATION_SOURCE,
    margin_from_scores,
    threshold_from_scores,
)
from indexer.serving.defaults import DEFAULT_THRESHOLD, SURFACE_PHOTOS
from indexer.serving.identifier import Identifier, StageTimer
from indexer.serving.query_photos import QuerySignature
from indexer.serving.thresholds import DEFAULT_MIN_MARGIN, calibration_applies, save_threshold
from indexer.store.database import SETTING_THRESHOLD, SETTING_THRESHOLD_INFO, Store
from indexer.store.schema import ImageRecord, SignatureRecord, Surface

log = logging.getLogger("barkid.recalibration")

GALLERY_SOURCE = "gallery-impostors"
PRECEDENCES = ("raise", "replace")
DEFAULT_SAMPLE = 200
RECORDS_DIR = "calibrations"  # under the data dir: every record written, one JSON file each


@dataclass(frozen=True)
class GalleryPhoto:
    """One sampled enrolled photo: its image id, its tree, its stored file (under the data dir)."""

    image_id: int
    tree_id: int
    path: str


def gallery_photos(store: Store, descriptor_model: str, vocabulary_version: str) -> tuple[np.ndarray, np.ndarray,
                                                                                            list[GalleryPhoto]]:
    """The indexed photos (a signature of this model and vocabulary): their ids (n,) int64, their
    trees (n,) int64, and those with a stored file."""
    query = (select(ImageRecord.id, Surface.tree_id, ImageRecord.path)
             .join(Surface, ImageRecord.surface_id == Surface.id)
             .join(SignatureRecord, SignatureRecord.image_id == ImageRecord.id)
             .where(SignatureRecord.descriptor_model == descriptor_model,
                    SignatureRecord.vocabulary_version == vocabulary_version).order_by(ImageRecord.id))
    with store.sessionmaker() as session:
        rows = session.execute(query).all()
    ids = np.fromiter((r[0] for r in rows), np.int64, len(rows))
    trees = np.fromiter((r[1] for r in rows), np.int64, len(rows))
    return ids, trees, [GalleryPhoto(int(i), int(t), p) for i, t, p in rows if p]


def sample_photos(photos: list[GalleryPhoto], size: int, seed: int = 0) -> list[GalleryPhoto]:
    """Up to `size` photos, one per tree (trees drawn at random with `seed`, a photo of each at
    random): each impostor score then speaks of another tree's bark."""
    rng = np.random.default_rng(seed)
    by_tree: dict[int, list[GalleryPhoto]] = {}
    for photo in photos:
        by_tree.setdefault(photo.tree_id, []).append(photo)
    trees = sorted(by_tree)
    chosen = rng.permutation(len(trees))[:size]
    return [by_tree[trees[i]][int(rng.integers(len(by_tree[trees[i]])))] for i in sorted(chosen)]


def impostor_scores(identifier: Identifier, photos: list[GalleryPhoto], ids: np.ndarray, trees: np.ndarray,
                    on_progress: Callable[[int], None] | None = None) -> np.ndarray:
    """The two best tree scores (n, 2) float64 of each photo queried as the service queries a
    photo (decoded at the query working size, its signature, then `search_signatures`) against the
    gallery without its own tree (`ids` (m,), `trees` (m,): the indexed photos and their trees).
    A photo whose file cannot be read or decoded scores nothing and is left out (the row is NaN).

    The vote pre-filter drops the left-out tree's votes after its nearest-neighbour search (as it
    drops those outside a geo filter's radius): the photo's own enrolled descriptors still take
    neighbour places there, so the other photos it votes for get fewer votes than a never-enrolled
    photo's would (docs/decisions/gallery-recalibration.md, what is not measured)."""
    out = np.full((len(photos), 2), np.nan)
    conf = identifier.query_conf
    for number, photo in enumerate(photos):
        try:
            data = (identifier.store.data_dir / photo.path).read_bytes()
            image = decode_image(data, name=f"image {photo.image_id}", max_side=conf.max_side)
        except (OSError, ImageError) as error:
            log.warning("recalibration: photo %s unreadable (%s); left out", photo.image_id, error)
            continue
        with identifier.blas.limit():
            signature, companion = identifier.maker.signatures(image, None, conf=conf)
            query = QuerySignature(signature, companion, spatial_neighbours(signature.keypoints, identifier.gv_alpha),
                                   photo_size(image))
            result = identifier.search_signatures([query], StageTimer(), top_k=2,
                                                  admissible=ids[trees != photo.tree_id])
        best = [c.score for c in result.candidates[:2]]
        out[number] = (best + [0.0, 0.0])[:2]
        if on_progress is not None:
            on_progress(number + 1)
    return out


def above_tail(scores: np.ndarray, target: float) -> float:
    """The least threshold that at most `target` of `scores` (n,) reach: just above the
    (⌊target·n⌋+1)-th highest (+1 for integer scores)."""
    ranked = np.sort(np.asarray(scores, np.float64))[::-1]
    allowed = int(np.floor(float(target) * len(ranked) + 1e-9))
    if allowed >= len(ranked):
        return float(ranked[-1])
    rejected = float(ranked[allowed])
    return rejected + 1.0 if np.all(ranked == np.round(ranked)) else float(np.nextafter(rejected, np.inf))


def base_record(store: Store, identifier: Identifier) -> dict[str, Any] | None:
    """The validation-set calibration the gallery's fit starts from: the stored record when it is
    one, else the one a gallery record carries; None when there is none, or it does not apply
    to this identifier (another model, GV, pre-filter: `calibration_applies`)."""
    stored = store.get_setting(SETTING_THRESHOLD)
    info = store.get_json_setting(SETTING_THRESHOLD_INFO) or {}
    if stored is None or not isinstance(info, dict):
        return None
    base = info.get("validation") if info.get("source") == GALLERY_SOURCE else info | {"threshold": json.loads(stored)}
    if not isinstance(base, dict) or not isinstance(base.get("threshold"), (int, float)):
        return None
    applies = calibration_applies(base, gv_alpha=identifier.gv_alpha, gv_rho=identifier.gv_rho,
                                  descriptor_model=identifier.scoring_model,
                                  query_max_side=identifier.query_conf.max_side,
                                  signature_max_side=identifier.signature_conf.max_side,
                                  similarity_tolerance=identifier.similarity_tolerance,
                                  prefilter=identifier.prefilter, check_model=identifier.check_model,
                                  vote_space=identifier.vote_space)
    return base if applies else None


def fit(impostors: np.ndarray, base: dict[str, Any] | None, precedence: str = "raise") -> dict[str, Any]:
    """The threshold and tree margin from the gallery's impostor scores (n, 2) (best, second-best
    tree) and the validation-set record `base` (None: the defaults, no positives).

    The gallery's own fit: with the base's positive scores (``positive_scores`` (p, 2)), where
    `barkid calibrate` would put it (`threshold_from_scores`, `margin_from_scores`) with the
    impostors as negatives; without, just above the impostors' tail (`above_tail`). ``raise``
    serves the larger of that and the base's, ``replace`` the gallery's own."""
    if precedence not in PRECEDENCES:
        raise ValueError(f"precedence must be one of {PRECEDENCES}, got {precedence!r}")
    negatives = np.asarray(impostors, np.float64).reshape(-1, 2)
    negatives = negatives[~np.isnan(negatives).any(axis=1)]
    if not len(negatives):
        raise ValueError("no impostor scores: no sampled photo could be read")
    target = float((base or {}).get("target_false_accept_rate") or DEFAULT_TARGET_FAR)
    positives = np.asarray((base or {}).get("positive_scores") or [], np.float64).reshape(-1, 2)
    if len(positives):
        own = threshold_from_scores(positives[:, 0], negatives[:, 0], target).threshold
        own_margin = margin_from_scores(positives, negatives, own, target)["min_margin"]
    else:
        own = above_tail(negatives[:, 0], target)
        own_margin = above_tail(negatives[:, 0] - negatives[:, 1], target)
    base_threshold = float(base["threshold"]) if base else None
    base_margin = float(base.get("min_margin") or DEFAULT_MIN_MARGIN) if base else DEFAULT_MIN_MARGIN
    if precedence == "replace":
        threshold, margin = own, own_margin
    else:
        threshold = max(own, DEFAULT_THRESHOLD if base_threshold is None else base_threshold)
        margin = max(own_margin, base_margin)
    accepted = positives[positives[:, 0] >= threshold] if len(positives) else positives
    return {
        "threshold": float(threshold), "min_margin": float(margin), "precedence": precedence,
        "gallery_threshold": float(own), "gallery_min_margin": float(own_margin),
        "base_threshold": base_threshold, "base_min_margin": base_margin,
        "target_false_accept_rate": target, "negatives": int(len(negatives)),
        "false_accept_rate": float(np.mean(negatives[:, 0] >= threshold)),
        "positives": int(len(positives)),
        "true_accept_rate": float(np.mean(positives[:, 0] >= threshold)) if len(positives) else None,
        "margin_decided_rate": (float(np.mean(accepted[:, 0] - accepted[:, 1] >= margin)) if len(accepted)
                                else None),
        "margin_false_decided_rate": float(np.mean(negatives[:, 0] - negatives[:, 1] >= margin)),
        "impostor_p99": float(np.percentile(negatives[:, 0], 99)), "impostor_max": float(negatives[:, 0].max()),
    }


def record_of(identifier: Identifier, fitted: dict[str, Any], base: dict[str, Any] | None,
              sample: int, gallery_images: int) -> dict[str, Any]:
    """The calibration record: the fit, what it was made with (as `barkid calibrate`'s, so that
    `calibration_applies` judges it alike), its source, sample and gallery size, and the base."""
    base = None if base is None else {k: v for k, v in base.items() if k != "validation"}
    return fitted | {
        "source": GALLERY_SOURCE, "sample": int(sample), "gallery_images": int(gallery_images),
        "descriptor_model": identifier.scoring_model, "gv_alpha": identifier.gv_alpha,
        "gv_rho": identifier.gv_rho, "query_max_side": identifier.query_conf.max_side,
        "surface_photos": SURFACE_PHOTOS, "similarity_tolerance": identifier.similarity_tolerance,
        "prefilter": identifier.prefilter, "vote_space": identifier.vote_space,
        "check_model": identifier.check_model, "companion": identifier.companion_record(), "validation": base,
        "base_source": VALIDATION_SOURCE if base is not None else "default",
        "time": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def write_record(store: Store, record: dict[str, Any]) -> None:
    """Serve the record (threshold and record, one transaction: `thresholds.save_threshold`) and
    keep a copy in ``<data dir>/calibrations/`` (the project's durable write), the history of
    every threshold the gallery moved."""
    stamp = record["time"].replace(":", "").replace("-", "")
    write_durable(store.data_dir / RECORDS_DIR / f"{stamp}-{GALLERY_SOURCE}.json",
                  json.dumps(record, indent=1).encode())
    save_threshold(store, record["threshold"], record)


def recalibrate(identifier: Identifier, *, sample: int = DEFAULT_SAMPLE, precedence: str = "raise", seed: int = 0,
                store_record: bool = True, on_progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Score `sample` gallery photos as impostors, fit the threshold (`fit`), write the record
    (with `store_record`) and return it (with ``impostor_scores`` (n, 2), not stored). A vote index
    being built is waited for first (`VotePrefilter.wait_built`), so the votes score the record."""
    store = identifier.store
    if identifier.votes is not None:
        identifier.votes.wait_built()
    identifier.catch_up()
    ids, trees, photos = gallery_photos(store, identifier.descriptor_model, identifier.vocabulary_version)
    chosen = sample_photos(photos, sample, seed)
    if len(np.unique(trees)) < 2 or not chosen:
        raise ValueError(f"recalibrating needs photos of at least two trees; the gallery has {len(np.unique(trees))}")
    base = base_record(store, identifier)
    scores = impostor_scores(identifier, chosen, ids, trees, on_progress)
    record = record_of(identifier, fit(scores, base, precedence), base, len(chosen), int(identifier.index.ntotal))
    if store_record:
        write_record(store, record)
    finite = scores[~np.isnan(scores).any(axis=1)]
    log.info("recalibrated from %d gallery impostors: threshold %g (gallery's own %g, base %s), margin %g",
             len(finite), record["threshold"], record["gallery_threshold"], record["base_threshold"],
             record["min_margin"])
    return record | {"impostor_scores": finite.tolist()}
