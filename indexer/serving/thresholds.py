"""The decision on the best trees of a query (`decide`) and what it is made with: the
novel-surface threshold (an explicit setting, the calibration stored by `barkid calibrate`, or
`DEFAULT_THRESHOLD`), the tree margin (calibrated with it, or `DEFAULT_MIN_MARGIN`), and whether a
stored calibration fits the GV that scores the queries.

The calibration lives in the settings table: ``threshold`` (a JSON number) and
``threshold_calibration`` (JSON: rates, counts, target, ``min_margin`` and its rates, GV α/ρ,
descriptor model, query working size, time); docs/decisions/calibration-records.md, docs/method.md (the decision).
"""

from __future__ import annotations

import json
import logging
import math
from typing import Any, NamedTuple

from indexer.serving.companion import companion_record_applies
from indexer.serving.defaults import DEFAULT_THRESHOLD, SURFACE_PHOTOS, THESIS_GV_ALPHA, THESIS_GV_RHO
from indexer.store.database import SETTING_THRESHOLD, SETTING_THRESHOLD_INFO, Store

log = logging.getLogger(__name__)

# The least lead, in verified matches, of the best tree over the second-best other tree when no
# calibration gives one (docs/decisions/tree-margin.md).
DEFAULT_MIN_MARGIN = 19.0


class Decision(NamedTuple):
    """What the best two trees' GV scores decide: novel (best below the threshold), ambiguous
    (above it, but the second-best other tree within `min_margin` of it), else the best tree.
    margin = best − second (second 0 with one tree), None without candidates."""

    novel: bool
    ambiguous: bool
    margin: float | None


def decide(scores: list[float], threshold: float, min_margin: float) -> Decision:
    """The decision on the GV scores of the ranked trees (best first, one per tree): below
    `threshold` → novel; else a lead over the second tree below `min_margin` → ambiguous (not
    novel, no single tree); else the best tree."""
    if not scores:
        return Decision(novel=True, ambiguous=False, margin=None)
    best = float(scores[0])
    margin = best - (float(scores[1]) if len(scores) > 1 else 0.0)
    if best < threshold:
        return Decision(novel=True, ambiguous=False, margin=margin)
    return Decision(novel=False, ambiguous=margin < min_margin, margin=margin)


class DecisionSettings(NamedTuple):
    """The threshold and tree margin one query is decided with, and where each came from
    ("setting" | "calibrated" | "default")."""

    threshold: float
    threshold_source: str
    min_margin: float
    margin_source: str


_UNCHECKED = object()


def calibration_applies(info: dict[str, Any], *, gv_alpha: int, gv_rho: float, descriptor_model: str,
                        query_max_side: Any = _UNCHECKED, signature_max_side: int | None = None,
                        similarity_tolerance: Any = _UNCHECKED, prefilter: Any = _UNCHECKED,
                        check_model: Any = _UNCHECKED, companion: Any = _UNCHECKED,
                        vote_space: Any = _UNCHECKED) -> bool:
    """Whether the calibration record `info` was made with this GV α, ρ, descriptor model, tree
    score (`surface_photos`: a surface scored by its best that many photos), when
    `similarity_tolerance` is given the same similarity check after GV (a record without one was
    made on GV's count alone: None), and, when `query_max_side` is given, query working size (a
    query detected at another size gets other match counts).

    A record without α or ρ counts as made with the thesis's α = 15, ρ = 0.33 (the only GV of
    the service that wrote such records), without `surface_photos` with trees scored by their
    best photo (1), without a model with any model, and without a query
    working size (or with None) with queries detected at the signature's own working size
    `signature_max_side` (as every query was before the service had a query working size).
    query_max_side: the working size queries are detected at now (`Identifier.query_conf`).
    `prefilter`, when given: the vote pre-filters add their vote check to a photo's score, so a
    record made under the bag of words (a record without a pre-filter) does not apply to them nor
    one of theirs to it. `check_model`,
    when given: the similarity check's transform (a record without one: ``similarity``).
    `companion`, when given: a fusion's `CompanionPlan` (None: no companion), whose limits the
    record must hold (a record without them: the full companion). `vote_space`, when given: the
    space the vote pre-filter searched (None: no votes), which moves the vote check's pairs (a
    record without one: the rows as stored, ``raw``, under a vote pre-filter)."""
    alpha, rho, model = info.get("gv_alpha"), info.get("gv_rho"), info.get("descriptor_model")
    applies = (int(THESIS_GV_ALPHA if alpha is None else alpha) == gv_alpha
               and math.isclose(float(THESIS_GV_RHO if rho is None else rho), gv_rho)
               and (model is None or model == descriptor_model)
               and int(info.get("surface_photos") or 1) == SURFACE_PHOTOS)
    if similarity_tolerance is not _UNCHECKED:
        recorded_tolerance = info.get("similarity_tolerance")
        applies = applies and (recorded_tolerance is None if similarity_tolerance is None else
                               recorded_tolerance is not None
                               and math.isclose(float(recorded_tolerance), float(similarity_tolerance)))
    if prefilter is not _UNCHECKED:  # either vote pre-filter: their space tells them apart (`vote_space`)
        applies = applies and ((info.get("prefilter") or "bow") == "bow") == (prefilter == "bow")
    if check_model is not _UNCHECKED:
        applies = applies and (info.get("check_model") or "similarity") == check_model
    if vote_space is not _UNCHECKED:
        voted = (info.get("prefilter") or "bow") != "bow"
        applies = applies and (info.get("vote_space") or ("raw" if voted else None)) == vote_space
    if companion is not _UNCHECKED:
        applies = applies and companion_record_applies(info.get("companion"), companion)
    if query_max_side is _UNCHECKED:
        return applies
    recorded = info.get("query_max_side")
    return applies and (signature_max_side if recorded is None else int(recorded)) == query_max_side


STALE_GROWTH = 2.0  # a calibration is stale once the gallery is this many times larger or smaller


def calibration_staleness(store: Store, images: int, threshold_source: str) -> dict[str, Any]:
    """{calibrated_gallery_images, calibration_stale, calibration_source, calibrated_at}: chance
    scores rise with the number of look-alike photos a query meets, so a threshold calibrated on
    a gallery of n photos is stale once the gallery holds more than STALE_GROWTH · n (or fewer
    than n / STALE_GROWTH): recalibrate (`POST /v1/admin/recalibrate`, `barkid calibrate`).
    Unknown (None) for a record without its gallery size. The source: ``validation-set``
    (`barkid calibrate`, a model upgrade; also a record made before sources were kept) or
    ``gallery-impostors`` (`indexer.pipeline.recalibration`); None unless calibrated."""
    info = store.get_json_setting(SETTING_THRESHOLD_INFO) or {}
    calibrated = threshold_source == "calibrated" and isinstance(info, dict)
    recorded = info.get("gallery_images") if calibrated else None
    stale = None
    if isinstance(recorded, int) and recorded > 0:
        stale = not (recorded / STALE_GROWTH <= images <= recorded * STALE_GROWTH)
    return {"calibrated_gallery_images": recorded, "calibration_stale": stale,
            "calibration_source": (info.get("source") or "validation-set") if calibrated else None,
            "calibrated_at": info.get("time") if calibrated else None}


def calibration_key(descriptor_model: str) -> str:
    """Settings key of a model upgrade's calibration of `descriptor_model` (its record with
    ``threshold``, `indexer.pipeline.upgrade`): what a query of that model is decided with when
    the stored calibration is another model's or absent (a query in flight across a switch or a
    rollback: docs/decisions/model-upgrade.md)."""
    return f"{SETTING_THRESHOLD_INFO}:{descriptor_model}"


def save_threshold(store: Store, threshold: float, info: dict[str, Any]) -> None:
    """Store a calibrated threshold and its record (one transaction)."""
    with store.session() as session:
        store.set_setting(SETTING_THRESHOLD, json.dumps(threshold), session)
        store.set_setting(SETTING_THRESHOLD_INFO, json.dumps(info), session)


class ThresholdLookup:
    """The threshold one identifier applies, read from the store on each query (one read of the
    calibration record per lookup), with one warning when the stored calibration does not fit."""

    def __init__(self, store: Store) -> None:
        self.store = store
        self._warned = False

    def current(self, *, override: float | None, gv_alpha: int, gv_rho: float,
                descriptor_model: str, **working_sizes: Any) -> tuple[float, str]:
        """(threshold, source): `override` ("setting"), else the calibrated one ("calibrated"),
        else DEFAULT_THRESHOLD ("default")."""
        settings = self.settings(override=override, gv_alpha=gv_alpha, gv_rho=gv_rho,
                                 descriptor_model=descriptor_model, **working_sizes)
        return settings.threshold, settings.threshold_source

    def settings(self, *, override: float | None, gv_alpha: int, gv_rho: float,
                 descriptor_model: str, **working_sizes: Any) -> DecisionSettings:
        """The threshold — `override` ("setting"), else the calibrated one ("calibrated"), else
        DEFAULT_THRESHOLD ("default") — and the minimum tree margin: the calibrated one, else
        DEFAULT_MIN_MARGIN.

        A GV score counts different things under other GV settings, another descriptor model or
        another query working size or similarity check (`working_sizes`: query_max_side,
        signature_max_side, similarity_tolerance), so a
        calibration made for others is not used (`calibration_applies`)."""
        stored = self.store.get_setting(SETTING_THRESHOLD)
        info = (self.store.get_json_setting(SETTING_THRESHOLD_INFO) or {}) if stored is not None else {}
        if stored is None or info.get("descriptor_model") not in (None, descriptor_model):
            own = self.store.get_json_setting(calibration_key(descriptor_model))
            if isinstance(own, dict) and "threshold" in own:  # the model's own, kept beside another's
                stored, info = json.dumps(own["threshold"]), own
        applies = stored is not None and calibration_applies(info, gv_alpha=gv_alpha, gv_rho=gv_rho,
                                                             descriptor_model=descriptor_model, **working_sizes)
        if stored is not None and not applies and not self._warned:
            log.warning("the stored threshold was calibrated for other GV settings, another model, "
                        "another tree score, another query working size, similarity check or pre-filter "
                        "(%s); using the defaults %g (threshold), %g (tree margin) until `barkid "
                        "calibrate` runs again", info, DEFAULT_THRESHOLD, DEFAULT_MIN_MARGIN)
            self._warned = True
        threshold, source = DEFAULT_THRESHOLD, "default"
        if override is not None:
            threshold, source = float(override), "setting"
        elif applies:
            try:
                threshold, source = float(json.loads(stored)), "calibrated"
            except (ValueError, TypeError):
                pass
        margin, margin_source = DEFAULT_MIN_MARGIN, "default"
        calibrated_margin = info.get("min_margin") if applies else None
        if isinstance(calibrated_margin, (int, float)) and math.isfinite(calibrated_margin):
            margin, margin_source = float(calibrated_margin), "calibrated"
        return DecisionSettings(threshold, source, margin, margin_source)
