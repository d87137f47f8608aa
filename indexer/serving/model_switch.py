"""The served model as a settings-table value, the model upgrade's record, and the switch.

A service serves its `descriptor` setting until the settings table names another model
(``served_model``: {"descriptor", "precision", "weights_dir"}); every process reads that value
and opens the model it names, so the switch is one transaction that every process sees.

An upgrade (`indexer.pipeline.upgrade`) computes the new model's signatures beside the served
ones and calibrates it; its record (``model_upgrade``) holds the progress, the calibration and,
after the switch, what was served before, so that `rollback` writes it back in one transaction.

Several processes may share the database: one at a time runs the upgrade, the one holding its
lease (``lease_owner``, ``lease_until`` in the record, the bulk jobs' lease by another means: the
record is replaced only by compare-and-set on its stored text, so of two writers one wins). The
holder renews it while it works; a process that dies leaves it to run out, and another takes the
job over. docs/decisions/model-upgrade.md.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import update
from sqlalchemy.orm import Session

from indexer.serving.backends import ServedDescriptors, resolve_descriptors
from indexer.serving.thresholds import calibration_key
from indexer.store.database import SETTING_THRESHOLD, SETTING_THRESHOLD_INFO, Store, insert_if_absent
from indexer.store.schema import Setting, utcnow

SETTING_SERVED_MODEL = "served_model"
SETTING_MODEL_UPGRADE = "model_upgrade"
RUNNING = ("reindexing", "calibrating")  # an upgrade in these states is resumed, never started twice
SWITCHED = "switched"
LEASE_KEYS = ("lease_owner", "lease_until", "claims")  # written by the lease functions alone
CAS_ATTEMPTS = 20  # compare-and-set tries before a writer gives up (only its own heartbeat competes)


class UpgradeConflict(ValueError):
    """An upgrade asked for while one runs, a switch without a calibration, a rollback with
    nothing to go back to."""


class UpgradeLeaseLost(UpgradeConflict):
    """This process no longer holds the upgrade's lease: another took it over."""


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def model_spec(descriptor: str, precision: str = "int8", weights_dir: str | None = None) -> dict[str, Any]:
    """What the ``served_model`` setting holds (weights_dir as a string, None: the shipped weights)."""
    return {"descriptor": str(descriptor), "precision": str(precision),
            "weights_dir": None if weights_dir is None else str(weights_dir)}


def spec_descriptors(spec: dict[str, Any]) -> ServedDescriptors:
    """The backends of a `model_spec` (`backends.resolve_descriptors`)."""
    weights = spec.get("weights_dir")
    return resolve_descriptors(spec["descriptor"], spec["precision"], None if weights is None else Path(weights))


def scoring_model_of(served: ServedDescriptors) -> str:
    """What a GV score of these backends counts (`SignatureMaker.scoring_model`): "backend" or
    "backend+companion" model ids; the name of its own index files (`database.model_index_path`)."""
    return served.backend.model_id + ("" if served.companion is None else f"+{served.companion.model_id}")


def served_model(store: Store, session: Session | None = None) -> dict[str, Any] | None:
    """The model the settings table names (`model_spec`), None: the service's own setting."""
    value = store.get_json_setting(SETTING_SERVED_MODEL, None, session)
    return value if isinstance(value, dict) else None


def upgrade_record(store: Store, session: Session | None = None) -> dict[str, Any] | None:
    """The record of the last model upgrade (what /readyz and GET /v1/admin/reindex show)."""
    value = store.get_json_setting(SETTING_MODEL_UPGRADE, None, session)
    return value if isinstance(value, dict) else None


def upgrade_summary(record: dict[str, Any] | None) -> dict[str, Any] | None:
    """What /readyz shows of the record: status, target, progress, the new model's threshold, error."""
    if record is None:
        return None
    calibration = record.get("calibration") if isinstance(record.get("calibration"), dict) else {}
    return {"status": record.get("status"), "target": record.get("target"), "target_model": record.get("target_model"),
            "done": record.get("done"), "photos": record.get("photos"), "threshold": calibration.get("threshold"),
            "error": record.get("error"), "updated": record.get("updated")}


def stored_upgrade_record(store: Store, session: Session | None = None) -> tuple[str | None, dict[str, Any] | None]:
    """The record's stored text (what a compare-and-set compares) and the record."""
    text = store.get_setting(SETTING_MODEL_UPGRADE, None, session)
    value = None if text is None else json.loads(text)
    return text, value if isinstance(value, dict) else None


def replace_upgrade_record(store: Store, expected: str | None, record: dict[str, Any],
                           session: Session | None = None) -> dict[str, Any] | None:
    """Write `record` where the stored text is still `expected` (None: no record yet): one
    UPDATE … WHERE value = expected, so of processes replacing the same record one wins
    (PostgreSQL re-checks the row once the first commits; SQLite has one writer). The record
    written, or None when another wrote first."""
    if session is None:
        with store.session() as own:
            return replace_upgrade_record(store, expected, record, own)
    record = record | {"updated": now()}
    insert_if_absent(session, Setting, [Setting.key], key=SETTING_MODEL_UPGRADE, value="null", updated=utcnow())
    changed = session.execute(update(Setting).where(
        Setting.key == SETTING_MODEL_UPGRADE, Setting.value == ("null" if expected is None else expected))
        .values(value=json.dumps(record, sort_keys=True), updated=utcnow())).rowcount
    session.expire_all()
    return record if changed else None


def lease_live(record: dict[str, Any] | None) -> bool:
    """Whether a process holds the record's lease (named, not run out)."""
    return bool(record and record.get("lease_owner")) and float(record.get("lease_until") or 0) > time.time()


def save_upgrade_record(store: Store, changes: dict[str, Any], owner: str, *,
                        release: bool = False) -> dict[str, Any]:
    """Write `changes` over the stored record while `owner` holds its lease (`release`: and give
    the lease back); UpgradeLeaseLost when another process holds it now."""
    for _ in range(CAS_ATTEMPTS):
        text, current = stored_upgrade_record(store)
        if current is None or current.get("lease_owner") != owner:
            raise UpgradeLeaseLost(f"the model upgrade's lease is held by {(current or {}).get('lease_owner')}")
        merged = current | {k: v for k, v in changes.items() if k not in LEASE_KEYS}
        if release:
            merged |= {"lease_owner": None, "lease_until": None}
        written = replace_upgrade_record(store, text, merged)
        if written is not None:
            return written
    raise UpgradeLeaseLost("the model upgrade's record kept changing under its writer")


def claim_upgrade(store: Store, owner: str, lease_s: float, *,
                  holder_gone: Callable[[str], bool] = lambda _: False) -> tuple[dict[str, Any], str] | None:
    """Take the lease of an upgrade waiting to run (reindexing or calibrating) when no live
    process holds it (none named, run out, or `holder_gone`); (the record, the previous holder or
    ''), or None when there is nothing to run or another process runs it."""
    for _ in range(CAS_ATTEMPTS):
        text, record = stored_upgrade_record(store)
        if record is None or record.get("status") not in RUNNING:
            return None
        holder = record.get("lease_owner") or ""
        if holder and holder != owner and lease_live(record) and not holder_gone(holder):
            return None
        claims = [*record.get("claims", []), owner][-20:] if holder != owner else record.get("claims", [])
        written = replace_upgrade_record(store, text, record | {
            "lease_owner": owner, "lease_until": time.time() + lease_s, "claims": claims})
        if written is not None:
            return written, "" if holder == owner else holder
    return None


def renew_upgrade_lease(store: Store, owner: str, lease_s: float) -> bool:
    """Extend `owner`'s lease (its heartbeat); False when it no longer holds it."""
    for _ in range(CAS_ATTEMPTS):
        text, record = stored_upgrade_record(store)
        if record is None or record.get("lease_owner") != owner:
            return False
        if replace_upgrade_record(store, text, record | {"lease_until": time.time() + lease_s}) is not None:
            return True
    return False


def _put(store: Store, session: Session, key: str, value: str | None) -> None:
    """Set `key` to `value`, or remove it for None (inside `session`'s transaction)."""
    if value is not None:
        store.set_setting(key, value, session)
        return
    row = session.get(Setting, key)
    if row is not None:
        session.delete(row)
        session.flush()


def _decision_values(store: Store, session: Session) -> dict[str, Any]:
    return {"served_model": store.get_setting(SETTING_SERVED_MODEL, None, session),
            "threshold": store.get_setting(SETTING_THRESHOLD, None, session),
            "threshold_calibration": store.get_setting(SETTING_THRESHOLD_INFO, None, session)}


def _write_decision_values(store: Store, session: Session, values: dict[str, Any]) -> None:
    _put(store, session, SETTING_SERVED_MODEL, values.get("served_model"))
    _put(store, session, SETTING_THRESHOLD, values.get("threshold"))
    _put(store, session, SETTING_THRESHOLD_INFO, values.get("threshold_calibration"))


def switch(store: Store, owner: str) -> dict[str, Any]:
    """Serve the upgrade's model: ``served_model``, ``threshold`` and ``threshold_calibration``
    written in one transaction, what they held kept in the record for `rollback`, the lease of
    `owner` given back. Refused (`UpgradeConflict`) unless the upgrade's signatures are computed
    and calibrated, and `owner` holds the lease (`UpgradeLeaseLost`)."""
    with store.session() as session:
        text, record = stored_upgrade_record(store, session)
        if record is not None and record.get("lease_owner") != owner:
            raise UpgradeLeaseLost(f"the model upgrade's lease is held by {record.get('lease_owner')}")
        if record is None or record.get("status") != "calibrated":
            raise UpgradeConflict("no calibrated model upgrade to switch to"
                                  + ("" if record is None else f" (the upgrade is {record.get('status')})"))
        calibration = record.get("calibration")
        if not isinstance(calibration, dict) or "threshold" not in calibration:
            raise UpgradeConflict("the model upgrade has no calibration of the new model: it is not switched")
        previous = _decision_values(store, session)
        _write_decision_values(store, session, {
            "served_model": json.dumps(record["target"], sort_keys=True),
            "threshold": json.dumps(calibration["threshold"]),
            "threshold_calibration": json.dumps(calibration, sort_keys=True)})
        written = replace_upgrade_record(store, text, record | {
            "status": SWITCHED, "previous": previous, "switched": now(), "lease_owner": None, "lease_until": None},
            session)
        if written is None:  # the record changed since it was read: nothing of this transaction stays
            raise UpgradeLeaseLost("the model upgrade's record changed while it was switched")
        return written


def rollback(store: Store) -> dict[str, Any]:
    """Serve again what was served before the switch (one transaction); the record then holds the
    upgrade's values, so that a second rollback would go back to the new model."""
    with store.session() as session:
        text, record = stored_upgrade_record(store, session)
        if record is not None and (record.get("status") in RUNNING or lease_live(record)):
            raise UpgradeConflict(f"a model upgrade to {record['target']['descriptor']} is {record.get('status')} "
                                  f"(held by {record.get('lease_owner') or 'no process yet'}): it cannot be "
                                  "rolled back now")
        if record is None or not isinstance(record.get("previous"), dict):
            raise UpgradeConflict("no model switch to roll back")
        values = _decision_values(store, session)
        _write_decision_values(store, session, record["previous"])
        status = "rolled_back" if record.get("status") == SWITCHED else SWITCHED
        written = replace_upgrade_record(store, text, record | {"status": status, "previous": values, status: now()},
                                         session)
        if written is None:
            raise UpgradeConflict("the model upgrade's record changed meanwhile (an upgrade was just asked "
                                  "for): nothing was rolled back")
        return written


def keep_served_calibration(store: Store) -> None:
    """Keep the stored calibration also under its model's own key (`thresholds.calibration_key`),
    so that queries of that model in flight during a switch still find theirs."""
    with store.session() as session:
        threshold = store.get_setting(SETTING_THRESHOLD, None, session)
        info = store.get_json_setting(SETTING_THRESHOLD_INFO, None, session)
        if threshold is None or not isinstance(info, dict) or not info.get("descriptor_model"):
            return
        store.set_setting(calibration_key(str(info["descriptor_model"])),
                          json.dumps(info | {"threshold": json.loads(threshold)}, sort_keys=True), session)
