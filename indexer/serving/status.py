"""What readiness and metrics report: the identifier's status, catalogue counts, whether the database answers."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict

from sqlalchemy import func, select, text

from indexer.serving.backends import DEFAULT_BUDGET_RATIO, load_selection, registry_figures, registry_words
from indexer.serving.recalibration_jobs import ACTIVE, last_finished, latest_recalibration
from indexer.serving.thresholds import calibration_staleness
from indexer.store.database import Store
from indexer.store.schema import ImageRecord, SignatureRecord, Surface, Tree


class IdentifierStatus(TypedDict):
    """`Identifier.status()`: what /readyz shows and /metrics exports."""

    trees: int
    surfaces: int
    images: int
    indexed_images: int
    stale_images: int
    index_kind: str
    index_generation: int
    database_generation: int
    # The last catch-up with other processes' writes by the change log: generations, photos, ms.
    last_catch_up: dict | None
    descriptor: str  # what is served: the backend's name (sift, deepbark, ...) or a fusion (sift+deepbark)
    descriptor_model: str  # the backend's model id (the BoW and the index are its)
    companion_model: str | None  # a fusion's learned model id, described at the backend's keypoints
    images_without_companion: int  # images GV scores by the backend alone until `barkid index reindex`
    vocabulary_version: str
    threshold: float
    threshold_source: str
    min_margin: float  # least lead of the best tree over the second-best other tree
    margin_source: str
    candidates: int
    query_max_side: int | None  # longest side (px) a query photo is detected at; None: no limit
    radius_km: float
    gv_alpha: int
    gv_rho: float
    similarity_tolerance: float | None  # the similarity check after GV; None: GV's count alone
    prefilter: str  # which photos GV sees: descriptor votes or the BoW search (`prefilter.PREFILTERS`)
    companion: dict | None  # a fusion companion's plan: keypoints, shortlist, thread (`companion.CompanionPlan`)
    votes: dict | None  # the vote index: kind, nlist, descriptors, photos, generation; None with bow
    calibrated_gallery_images: int | None  # photos enrolled when the threshold was calibrated
    calibration_stale: bool | None  # the gallery has since grown or shrunk past 2×: calibrate again
    calibration_source: str | None  # validation-set | gallery-impostors; None unless calibrated
    calibrated_at: str | None  # when the served calibration was made (ISO 8601)
    recalibrating: bool  # a recalibration from the gallery is queued or running
    recalibration: dict | None  # the last one: id, status, trigger, done of sample, times, threshold, error
    last_recalibrated: str | None  # when a recalibration last ended done


@dataclass(frozen=True)
class CatalogueCounts:
    """Rows enrolled, and the images whose signature is of the served model and vocabulary."""

    trees: int
    surfaces: int
    images: int
    current_images: int

    @property
    def stale_images(self) -> int:
        """Images the index cannot hold until `barkid index reindex` (another model or vocabulary)."""
        return self.images - self.current_images


def catalogue_counts(store: Store, *, descriptor_model: str, vocabulary_version: str) -> CatalogueCounts:
    with store.sessionmaker() as session:
        images = session.scalar(select(func.count()).select_from(ImageRecord)) or 0
        trees = session.scalar(select(func.count()).select_from(Tree)) or 0
        surfaces = session.scalar(select(func.count()).select_from(Surface)) or 0
        current = session.scalar(select(func.count()).select_from(SignatureRecord).where(
            SignatureRecord.descriptor_model == descriptor_model,
            SignatureRecord.vocabulary_version == vocabulary_version)) or 0
    return CatalogueCounts(int(trees), int(surfaces), int(images), int(current))


def images_without_signature(store: Store, descriptor_model: str) -> int:
    """Enrolled images that have no signature row of `descriptor_model`."""
    with store.sessionmaker() as session:
        images = session.scalar(select(func.count()).select_from(ImageRecord)) or 0
        have = session.scalar(select(func.count()).select_from(SignatureRecord).where(
            SignatureRecord.descriptor_model == descriptor_model)) or 0
    return max(0, int(images) - int(have))


def check_database(store: Store) -> None:
    """Raise (the driver's error) unless the database answers a trivial query."""
    with store.sessionmaker() as session:
        session.execute(text("SELECT 1"))


def image_count(store: Store) -> int:
    """Enrolled images, of any model."""
    with store.sessionmaker() as session:
        return int(session.scalar(select(func.count()).select_from(ImageRecord)) or 0)


def fusion_cost_status(descriptor: str, weights_dir: Path | str | None = None) -> dict[str, Any] | None:
    """For /readyz: what the selection record of `weights_dir` measured of the served fusion's
    cost — {"ratio" (its identify time over SIFT's, one run), "budget_ratio", "within_budget",
    "sift_p50_ms", "served_p50_ms", "plan", "cpu", "result"} — or None when `descriptor` is no
    fusion or the record holds no cost of it (`barkid select --fusion-cost`)."""
    if "+" not in descriptor:
        return None
    record = load_selection(None if weights_dir is None else Path(weights_dir)) or {}
    cost = record.get("cost")
    if not isinstance(cost, dict) or cost.get("descriptor") != descriptor:
        return None
    try:
        ratio, budget = float(cost["ratio"]), float(cost.get("budget_ratio") or DEFAULT_BUDGET_RATIO)
    except (KeyError, TypeError, ValueError):
        return None
    return {"ratio": ratio, "budget_ratio": budget, "within_budget": ratio <= budget,
            **{k: cost.get(k) for k in ("sift_p50_ms", "served_p50_ms", "plan", "cpu", "result")}}


def registry_status(descriptor: str, weights_dir: Path | str | None = None) -> dict[str, Any] | None:
    """For /readyz: what the selection record of `weights_dir` measured of `descriptor` at
    registry size (`barkid select --registry`) — `backends.registry_figures` (photos, right tree
    and SIFT's, p50 and SIFT's, the time budget and whether the p50 is within it, whether the
    target's gallery size was measured), `says` in words and `targets_met` (each registry target
    at the size measured) — or None when the record holds no registry figure of it."""
    record = load_selection(None if weights_dir is None else Path(weights_dir)) or {}
    figures = registry_figures(record, descriptor)
    if figures is None:
        return None
    met = (record["registry"].get("targets_met") or {}).get(descriptor)
    return {**figures, "says": registry_words(figures), "targets_met": met if isinstance(met, dict) else None}


def calibration_status(store: Store, images: int, threshold_source: str) -> dict:
    """What /readyz says of the calibration: its staleness and source (`calibration_staleness`),
    the last recalibration from the gallery (its state and threshold, no scores), whether one is
    queued or running, and when one last ended done."""
    latest = latest_recalibration(store)
    summary = None
    if latest is not None:
        result = latest.pop("result") or {}
        summary = latest | {"threshold": result.get("threshold"), "gallery_images": result.get("gallery_images")}
    finished = last_finished(store) if summary is None or summary["status"] != "done" else summary
    return {**calibration_staleness(store, images, threshold_source),
            "recalibrating": summary is not None and summary["status"] in ACTIVE,
            "recalibration": summary, "last_recalibrated": None if finished is None else finished["finished"]}
