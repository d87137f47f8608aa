"""The served model as a settings-table value, the model upgrade's record, and the switch.

A service serves its `descriptor` setting until the settings table names another model
(``served_model``: {"descriptor", "precision", "weights_dir"}); every process reads that value
and opens the model it names, so the switch is one transaction that every process sees.

An upgrade (`indexer.pipeline.upgrade`) computes the new model's signatures beside the served
ones and calibrates it; its record (``model_upgrade``) holds the progress, the calibration and,
after the switch, what was served before, so that `rollback` writes it back in one transaction.
docs/decisions/model-upgrade.md.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from indexer.serving.backends import ServedDescriptors, resolve_descriptors
from indexer.serving.thresholds import calibration_key
from indexer.store.database import SETTING_THRESHOLD, SETTING_THRESHOLD_INFO, Store
from indexer.store.schema import Setting

SETTING_SERVED_MODEL = "served_model"
SETTING_MODEL_UPGRADE = "model_upgrade"
RUNNING = ("reindexing", "calibrating")  # an upgrade in these states is resumed, never started twice
SWITCHED = "switched"


class UpgradeConflict(ValueError):
    """An upgrade asked for while one runs, a switch without a calibration, a rollback with
    nothing to go back to."""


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


def save_upgrade_record(store: Store, record: dict[str, Any], session: Session | None = None) -> dict[str, Any]:
    record = record | {"updated": now()}
    store.set_setting(SETTING_MODEL_UPGRADE, json.dumps(record, sort_keys=True), session)
    return record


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


def switch(store: Store) -> dict[str, Any]:
    """Serve the upgrade's model: ``served_model``, ``threshold`` and ``threshold_calibration``
    written in one transaction, what they held kept in the record for `rollback`. Refused
    (`UpgradeConflict`) unless the upgrade's signatures are computed and calibrated."""
    with store.session() as session:
        record = upgrade_record(store, session)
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
        return save_upgrade_record(store, record | {"status": SWITCHED, "previous": previous,
                                                    "switched": now()}, session)


def rollback(store: Store) -> dict[str, Any]:
    """Serve again what was served before the switch (one transaction); the record then holds the
    upgrade's values, so that a second rollback would go back to the new model."""
    with store.session() as session:
        record = upgrade_record(store, session)
        if record is None or not isinstance(record.get("previous"), dict):
            raise UpgradeConflict("no model switch to roll back")
        values = _decision_values(store, session)
        _write_decision_values(store, session, record["previous"])
        status = "rolled_back" if record.get("status") == SWITCHED else SWITCHED
        return save_upgrade_record(store, record | {"status": status, "previous": values, status: now()}, session)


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
