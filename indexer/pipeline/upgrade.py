"""A model upgrade as a job: the new model's signatures computed beside the served ones, the new
model calibrated on them, then the switch (`serving.model_switch`), while the old model serves.

The job's record (``model_upgrade`` in the settings table) says where it is: ``reindexing`` (with
``done`` of ``photos``), ``calibrating``, ``calibrated``, ``switched``, ``rolled_back`` or ``failed``
(``error``). A job left ``reindexing`` or ``calibrating`` by a stopped process is run again by the
next (`barkid serve` at start, or `barkid index reindex --background` once more): photos that
already have the new model's signatures are skipped. Of several processes on one database, the
one holding the record's lease runs it (`model_switch.claim_upgrade`), renewing it every third of
the lease; another takes it over once a dead holder's lease has run out.

The new model is calibrated as `barkid calibrate` does, on the folders the job was given:
``positives`` (held-out photos of enrolled surfaces) and ``negatives`` (photos of surfaces never
enrolled); the switch is refused without that calibration. docs/decisions/model-upgrade.md.
"""

from __future__ import annotations

import logging
import threading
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
    UpgradeLeaseLost,
    claim_upgrade,
    keep_served_calibration,
    lease_live,
    now,
    renew_upgrade_lease,
    replace_upgrade_record,
    save_upgrade_record,
    scoring_model_of,
    spec_descriptors,
    switch,
    upgrade_record,
)
from indexer.serving.model_switch import stored_upgrade_record as stored_record
from indexer.serving.thresholds import calibration_key
from indexer.store.database import Store

log = logging.getLogger("barkid.upgrade")

PROGRESS_EVERY_S = 1.0  # the record's progress is written at most this often
DEFAULT_LEASE_S = 30.0  # the job lease's default (`job_lease_seconds`)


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
                  negatives: list[Path], target_far: float = DEFAULT_TARGET_FAR, owner: str,
                  lease_s: float = DEFAULT_LEASE_S) -> dict[str, Any]:
    """Record a new upgrade to the model `target` (`model_switch.model_spec`) from `served`, its
    lease held by `owner`. Refused (`UpgradeConflict`) while another runs or holds the lease (also
    when two are asked for at once: one record is written) or when `target` is what is served;
    ValueError for calibration folders without photos or a rate outside [0, 1]."""
    if not 0.0 <= float(target_far) <= 1.0:
        raise ValueError(f"target_far must be in [0, 1], got {target_far}")
    calibration_photos(positives, negatives)
    if target == served:
        raise UpgradeConflict(f"{target['descriptor']} is the model served now")
    resolved = _scoring_model(target)
    if resolved is not None and resolved == _scoring_model(served):  # e.g. "auto" named by what it serves
        raise UpgradeConflict(f"{target['descriptor']} is {resolved}, the model served now")
    text, record = stored_record(store)
    if record is not None and (record.get("status") in RUNNING or lease_live(record)):
        raise UpgradeConflict(f"a model upgrade to {record['target']['descriptor']} is {record['status']}")
    written = replace_upgrade_record(store, text, {
        "status": "reindexing", "target": target, "from": served, "target_model": None,
        "positives": [str(p) for p in positives], "negatives": [str(p) for p in negatives],
        "target_far": float(target_far), "photos": None, "done": 0, "counts": None,
        "calibration": None, "error": None, "started": now(), "previous": None,
        "lease_owner": owner, "lease_until": time.time() + lease_s, "claims": [owner]})
    if written is None:
        raise UpgradeConflict("another model upgrade was asked for at the same moment; it runs")
    return written


class _Heartbeat:
    """Renews `owner`'s lease every third of `lease_s` on a thread of its own while the job runs;
    `lost` once another process holds it."""

    def __init__(self, store: Store, owner: str, lease_s: float) -> None:
        self.store, self.owner, self.lease_s = store, owner, lease_s
        self.lost = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="model-upgrade-lease", daemon=True)

    def __enter__(self) -> _Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *_) -> None:
        self._stop.set()
        self._thread.join(30)

    def _run(self) -> None:
        while not self._stop.wait(self.lease_s / 3):
            try:
                if not renew_upgrade_lease(self.store, self.owner, self.lease_s):
                    self.lost = True
                    return
            except Exception:  # a database hiccup: the next beat tries again
                log.exception("renewing the model upgrade's lease")

    def check(self) -> None:
        if self.lost:
            raise UpgradeLeaseLost("the model upgrade's lease was taken by another process")


class _Progress:
    """Writes the reindex's progress to the record, at most every PROGRESS_EVERY_S seconds, and
    stops the reindex (UpgradeLeaseLost) once another process holds the lease."""

    def __init__(self, store: Store, record: dict[str, Any], beat: _Heartbeat) -> None:
        self.store, self.record, self.beat, self._last = store, record, beat, 0.0

    def __call__(self, done: int, total: int, counts: dict[str, int]) -> None:
        self.beat.check()
        if done < total and time.monotonic() - self._last < PROGRESS_EVERY_S:
            return
        self._last = time.monotonic()
        self.record = save_upgrade_record(self.store, {"done": done, "photos": total, "counts": dict(counts)},
                                          self.beat.owner)


def run_upgrade(store: Store, open_target: Callable[[dict[str, Any]], Identifier], *, owner: str,
                lease_s: float = DEFAULT_LEASE_S, holder_gone: Callable[[str], bool] = lambda _: False,
                served_scoring_model: str | None = None, progress: bool = False,
                switch_when_done: bool = True) -> tuple[dict[str, Any], Identifier | None]:
    """Carry the recorded upgrade on from where it stands, holding its lease as `owner`: reindex
    beside (resuming), calibrate, catch up with photos enrolled meanwhile, switch. `open_target(spec)`
    opens the new model's identifier (an index file of its own). Returns (the record, that
    identifier; None when the job failed — the record says why — or another process took it over).
    UpgradeConflict when there is nothing to run or a live process holds it."""
    claimed = claim_upgrade(store, owner, lease_s, holder_gone=holder_gone)
    if claimed is None:
        record = upgrade_record(store)
        if record is not None and record.get("status") in RUNNING:
            raise UpgradeConflict(f"the model upgrade is run by {record.get('lease_owner')}")
        raise UpgradeConflict("no model upgrade is waiting to run")
    record, previous = claimed
    if previous:
        log.warning("model upgrade taken over from %s, whose lease ran out", previous)
        record = save_upgrade_record(store, {"taken_over": int(record.get("taken_over") or 0) + 1}, owner)
    with _Heartbeat(store, owner, lease_s) as beat:
        try:
            return _carry_on(store, open_target, record, beat, served_scoring_model, progress, switch_when_done)
        except UpgradeLeaseLost as lost:  # another process carries the job on
            log.warning("model upgrade: %s; left to it", lost)
            return upgrade_record(store) or record, None
        except Exception as error:  # the job's end: the record says why; a new request starts afresh
            log.exception("model upgrade failed")
            try:
                failed = save_upgrade_record(store, {"status": "failed", "error": f"{type(error).__name__}: {error}"},
                                             owner, release=True)
            except UpgradeLeaseLost:
                failed = upgrade_record(store) or record
            return failed, None


def _carry_on(store: Store, open_target: Callable[[dict[str, Any]], Identifier], record: dict[str, Any],
              beat: _Heartbeat, served_scoring_model: str | None, progress: bool,
              switch_when_done: bool) -> tuple[dict[str, Any], Identifier]:
    owner = beat.owner
    target = open_target(record["target"])
    if target.scoring_model == served_scoring_model:
        raise UpgradeConflict(f"{target.scoring_model} is the model served now")
    record = save_upgrade_record(store, {"target_model": target.scoring_model}, owner)
    if record["status"] == "reindexing":
        tracker = _Progress(store, record, beat)
        target.reindex(progress=progress, beside=True, on_progress=tracker)
        record = save_upgrade_record(store, {"status": "calibrating"}, owner)
    positives, negatives = calibration_photos([Path(p) for p in record["positives"]],
                                              [Path(p) for p in record["negatives"]])
    calibration = calibrate(target, positives, negatives, float(record["target_far"]), store=False,
                            progress=progress).to_dict() | {"time": now()}
    beat.check()
    store.set_setting(calibration_key(target.scoring_model), calibration)
    target.reindex(progress=False, beside=True)  # the photos enrolled while it calibrated
    record = save_upgrade_record(store, {"status": "calibrated", "calibration": calibration}, owner,
                                 release=not switch_when_done)
    if switch_when_done:
        keep_served_calibration(store)
        record = switch(store, owner)
    return record, target
