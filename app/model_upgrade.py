"""The model upgrade job of one service: `indexer.pipeline.upgrade` run on a thread of its own
while the served identifier keeps answering, the new identifier handed to the service at the
switch, and `rollback`.

One job at a time per database (the record in the settings table says which runs); a job a
stopped process left running is resumed at start (`resume`).
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

from indexer.pipeline.upgrade import run_upgrade, start_upgrade
from indexer.serving.model_switch import RUNNING, SWITCHED, UpgradeConflict, upgrade_record
from indexer.serving.model_switch import rollback as rollback_switch

if TYPE_CHECKING:
    from app.service import Service

log = logging.getLogger("barkid.upgrade")


class ModelUpgrades:
    """Starts, resumes and rolls back model upgrades for `service`."""

    def __init__(self, service: Service) -> None:
        self.service = service
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def record(self) -> dict[str, Any] | None:
        return None if self.service.store is None else upgrade_record(self.service.store)

    def start(self, target: dict[str, Any], *, positives: list[Path], negatives: list[Path],
              target_far: float) -> dict[str, Any]:
        """Record the upgrade (refusals: `start_upgrade`) and run it on the job's thread."""
        assert self.service.store is not None, "open_store first"
        with self._lock:
            if self.running:
                raise UpgradeConflict("a model upgrade is running")
            record = start_upgrade(self.service.store, target, self.service.served_spec(), positives=positives,
                                   negatives=negatives, target_far=target_far)
            self._launch(self._run)
        return record

    def resume(self) -> str | None:
        """Run again a job a stopped process left reindexing or calibrating; a note, or None."""
        record = self.record()
        if record is None or record.get("status") not in RUNNING:
            return None
        with self._lock:
            if not self.running:
                self._launch(self._run)
        return f"model upgrade to {record['target']['descriptor']} resumed ({record['status']})"

    def rollback(self) -> dict[str, Any]:
        """Serve what was served before the switch (one transaction); the identifier of that model
        then catches up with photos enrolled since (`Identifier.reindex` beside, on the job's thread)."""
        assert self.service.store is not None, "open_store first"
        with self._lock:
            if self.running:
                raise UpgradeConflict("a model upgrade is running: it cannot be rolled back now")
            record = rollback_switch(self.service.store)
            self._launch(self._catch_up)
        return record

    def _launch(self, run) -> None:
        self._thread = threading.Thread(target=run, name="model-upgrade", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        service = self.service
        served = service.try_identifier()
        record, identifier = run_upgrade(service.store, service.open_identifier_for,
                                         served_scoring_model=None if served is None else served.scoring_model)
        if identifier is not None and record.get("status") == SWITCHED:
            service.adopt_identifier(record["target"], identifier)
            log.info("model upgrade: now serving %s", identifier.scoring_model)

    def _catch_up(self) -> None:
        identifier = self.service.try_identifier()
        if identifier is not None:
            try:
                identifier.reindex(progress=False, beside=True)
            except Exception:  # the photos stay stale (readiness counts them) until `barkid index reindex`
                log.exception("the rolled-back model could not catch up")
