"""A model upgrade as a job: the new model's signatures computed beside the served ones, the new
model calibrated on them, then the switch (`serving.model_switch`), while the old model serves.

The job's record (``model_upgrade`` in the settings table) says where it is: ``reindexing`` (with
``done`` of ``photos``), ``calibrating``, ``calibrated``, ``switched``, ``rolled_back`` or ``failed``
(``error``). A job left ``reindexing`` or ``calibrating`` by a stopped process is run again by the
next (`barkid serve` at start, or `barkid index reindex --background` once more): photos that
already have the new model's signatures are skipped.

The new model is calibrated as `barkid calibrate` does, on the folders the job was given:
``positives`` (held-out photos of enrolled surfaces) and ``negatives`` (photos of surfaces never
enrolled); the switch is refused without that calibration. docs/decisions/model-upgrade.md.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from indexer.core.signatures import BackendUnavailable
from indexer.pipeline.calibrate import DEFAULT_TARGET_FAR, calibrate, photo_files
from indexer.serving.identifier import Identifier
from indexer.serving.model_switch import (
    RUNNING,
    UpgradeConflict,
    keep_served_calibration,
    now,
    save_upgrade_record,
    scoring_model_of,
    spec_descriptors,
    switch,
    upgrade_record,
)
from indexer.serving.thresholds import calibration_key
from indexer.store.database import Store

log = logging.getLogger("barkid.upgrade")

PROGRESS_EVERY_S = 1.0  # the record's progress is written at most this often


def calibration_photos(positives: list[Path], negatives: list[Path]) -> tuple[list[Path], list[Path]]:
    """The photos under the calibration folders; ValueError saying why when a set is missing or empty."""
    try:
        found = photo_files(positives), photo_files(negatives)
    except OSError as error:  # missing, unreadable, a name too long
        raise ValueError(str(error)) from None
    if not found[0] or not found[1]:
        raise ValueError(f"calibrating the new model needs positive and negative photos; found "
                         f"{len(found[0])} positives and {len(found[1])} negatives")
    return found


def _scoring_model(spec: dict[str, Any]) -> str | None:
    """The scores a model spec's backends make (None when they cannot be loaded: the job says why)."""
    try:
        return scoring_model_of(spec_descriptors(spec))
    except (BackendUnavailable, ValueError, KeyError, OSError):
        return None


def start_upgrade(store: Store, target: dict[str, Any], served: dict[str, Any], *, positives: list[Path],
                  negatives: list[Path], target_far: float = DEFAULT_TARGET_FAR) -> dict[str, Any]:
    """Record a new upgrade to the model `target` (`model_switch.model_spec`) from `served`.
    Refused (`UpgradeConflict`) while another runs or when `target` is what is served;
    ValueError for calibration folders without photos or a rate outside [0, 1]."""
    if not 0.0 <= float(target_far) <= 1.0:
        raise ValueError(f"target_far must be in [0, 1], got {target_far}")
    calibration_photos(positives, negatives)
    if target == served:
        raise UpgradeConflict(f"{target['descriptor']} is the model served now")
    resolved = _scoring_model(target)
    if resolved is not None and resolved == _scoring_model(served):  # e.g. "auto" named by what it serves
        raise UpgradeConflict(f"{target['descriptor']} is {resolved}, the model served now")
    with store.session() as session:
        record = upgrade_record(store, session)
        if record is not None and record.get("status") in RUNNING:
            raise UpgradeConflict(f"a model upgrade to {record['target']['descriptor']} is {record['status']}")
        return save_upgrade_record(store, {
            "status": "reindexing", "target": target, "from": served, "target_model": None,
            "positives": [str(p) for p in positives], "negatives": [str(p) for p in negatives],
            "target_far": float(target_far), "photos": None, "done": 0, "counts": None,
            "calibration": None, "error": None, "started": now(), "previous": None}, session)


class _Progress:
    """Writes the reindex's progress to the record, at most every PROGRESS_EVERY_S seconds."""

    def __init__(self, store: Store, record: dict[str, Any]) -> None:
        self.store, self.record, self._last = store, record, 0.0

    def __call__(self, done: int, total: int, counts: dict[str, int]) -> None:
        if done < total and time.monotonic() - self._last < PROGRESS_EVERY_S:
            return
        self._last = time.monotonic()
        self.record = save_upgrade_record(self.store, self.record | {"done": done, "photos": total,
                                                                     "counts": dict(counts)})


def run_upgrade(store: Store, open_target: Callable[[dict[str, Any]], Identifier], *,
                served_scoring_model: str | None = None, progress: bool = False,
                switch_when_done: bool = True) -> tuple[dict[str, Any], Identifier | None]:
    """Carry the recorded upgrade on from where it stands: reindex beside (resuming), calibrate,
    catch up with photos enrolled meanwhile, switch. `open_target(spec)` opens the new model's
    identifier (an index file of its own). Returns (the record, that identifier; None when the
    job failed: the record says why)."""
    record = upgrade_record(store)
    if record is None or record.get("status") not in RUNNING:
        raise UpgradeConflict("no model upgrade is waiting to run")
    try:
        target = open_target(record["target"])
        if target.scoring_model == served_scoring_model:
            raise UpgradeConflict(f"{target.scoring_model} is the model served now")
        record = save_upgrade_record(store, record | {"target_model": target.scoring_model})
        if record["status"] == "reindexing":
            tracker = _Progress(store, record)
            target.reindex(progress=progress, beside=True, on_progress=tracker)
            record = save_upgrade_record(store, tracker.record | {"status": "calibrating"})
        positives, negatives = calibration_photos([Path(p) for p in record["positives"]],
                                                  [Path(p) for p in record["negatives"]])
        calibration = calibrate(target, positives, negatives, float(record["target_far"]), store=False,
                                progress=progress).to_dict() | {"time": now()}
        store.set_setting(calibration_key(target.scoring_model), calibration)
        target.reindex(progress=False, beside=True)  # the photos enrolled while it calibrated
        record = save_upgrade_record(store, upgrade_record(store) | {"status": "calibrated",
                                                                     "calibration": calibration})
        if switch_when_done:
            keep_served_calibration(store)
            record = switch(store)
        return record, target
    except Exception as error:  # the job's end: the record says why; a new request starts afresh
        log.exception("model upgrade failed")
        failed = (upgrade_record(store) or record) | {"status": "failed", "error": f"{type(error).__name__}: {error}"}
        return save_upgrade_record(store, failed), None
