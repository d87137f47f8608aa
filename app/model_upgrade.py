"""The model upgrade job of one service: `indexer.pipeline.upgrade` run on a thread of its own
while the served identifier keeps answering, the new identifier handed to the service at the
switch, and `rollback`.

One job at a time per database (the record in the settings table says which runs), run by the
process holding its lease (`model_switch.claim_upgrade`). A job a stopped process left running is
resumed at start (`resume`) when no live process holds it, and a watcher takes it over once its
holder's lease has run out (the holder died).
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

from indexer.pipeline.upgrade import run_upgrade, start_upgrade
from indexer.serving.leases import holder_gone_here, process_name
from indexer.serving.model_switch import RUNNING, SWITCHED, UpgradeConflict, lease_live, upgrade_record
from indexer.serving.model_switch import rollback as rollback_switch

if TYPE_CHECKING:
    from app.service import Service

log = logging.getLogger("barkid.upgrade")


class ModelUpgrades:
    """Starts, resumes, takes over and rolls back model upgrades for `service`."""

    def __init__(self, service: Service) -> None:
        self.service = service
        self.owner = process_name()
        self.lease_s = service.settings.job_lease_seconds
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._watcher: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def record(self) -> dict[str, Any] | None:
        return None if self.service.store is None else upgrade_record(self.service.store)

    def start(self, target: dict[str, Any], *, positives: list[Path], negatives: list[Path],
              target_far: float) -> dict[str, Any]:
        """Record the upgrade with this process's lease (refusals: `start_upgrade`) and run it on
        the job's thread."""
        assert self.service.store is not None, "open_store first"
        with self._lock:
            if self.running:
                raise UpgradeConflict("a model upgrade is running")
            record = start_upgrade(self.service.store, target, self.service.served_spec(), positives=positives,
                                   negatives=negatives, target_far=target_far, owner=self.owner,
                                   lease_s=self.lease_s)
            self._launch(self._run)
        return record

    def resume(self) -> str | None:
        """Run again a job a stopped process left reindexing or calibrating, unless a live process
        holds it; then watch for a job whose holder died. A note, or None."""
        if self._watcher is None:
            self._watcher = threading.Thread(target=self._watch, name="model-upgrade-watch", daemon=True)
            self._watcher.start()
        record = self.record()
        if record is None or record.get("status") not in RUNNING:
            return None
        if not self._takeable(record):
            return f"model upgrade to {record['target']['descriptor']} is run by {record.get('lease_owner')}"
        with self._lock:
            if not self.running:
                self._launch(self._run)
        return f"model upgrade to {record['target']['descriptor']} resumed ({record['status']})"

    def close(self) -> None:
        self._stop.set()

    def rollback(self) -> dict[str, Any]:
        """Serve what was served before the switch (one transaction; refused while any process
        runs an upgrade); the identifier of that model then catches up with photos enrolled since
        (`Identifier.reindex` beside, on the job's thread)."""
        assert self.service.store is not None, "open_store first"
        with self._lock:
            if self.running:
                raise UpgradeConflict("a model upgrade is running: it cannot be rolled back now")
            record = rollback_switch(self.service.store)
            self._launch(self._catch_up)
        return record

    def _takeable(self, record: dict[str, Any]) -> bool:
        holder = record.get("lease_owner")
        return holder == self.owner or not lease_live(record) or holder_gone_here(holder)

    def _watch(self) -> None:
        """Every lease period: a job waiting to run whose holder's lease ran out is taken over."""
        while not self._stop.wait(self.lease_s):
            try:
                record = self.record()
                if record is None or record.get("status") not in RUNNING or not self._takeable(record):
                    continue
                with self._lock:
                    if not self.running:
                        self._launch(self._run)
            except Exception:  # the database unreachable: the next look tries again
                log.exception("looking at the model upgrade's lease")

    def _launch(self, run) -> None:
        self._thread = threading.Thread(target=run, name="model-upgrade", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        service = self.service
        served = service.try_identifier()
        try:
            record, identifier = run_upgrade(
                service.store, service.open_identifier_for, owner=self.owner, lease_s=self.lease_s,
                holder_gone=holder_gone_here, served_scoring_model=None if served is None else served.scoring_model)
        except UpgradeConflict as why:  # another process took it first, or it ended meanwhile
            log.info("model upgrade not run here: %s", why)
            return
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
