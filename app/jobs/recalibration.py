"""The threshold recalibrated from the gallery as a background job of the service.

A recalibration is queued by `POST /v1/admin/recalibrate` or, unless the `recalibration`
setting is ``off``, when a bulk job ends and the calibration is stale (`thresholds.STALE_GROWTH`).
One background thread per process looks for the queued one and takes its lease
(`recalibration_jobs.claim_recalibration`); a heartbeat renews the lease every third of
`job_lease_seconds` while `indexer.pipeline.recalibration.recalibrate` queries the sampled
photos, so one process at a time runs it and one whose process died is taken over once the lease
runs out. Identify keeps answering meanwhile; the new record is served from the next query on.
"""

from __future__ import annotations

import logging
import threading

from app.jobs.worker import IdentifierSource, process_name
from app.settings import Settings
from indexer.pipeline.recalibration import recalibrate
from indexer.serving.recalibration_jobs import (
    RecalibrationRunning,
    claim_recalibration,
    finish_recalibration,
    release_recalibration,
    renew_recalibration,
    request_recalibration,
)
from indexer.serving.thresholds import calibration_staleness
from indexer.store.database import Store

log = logging.getLogger("barkid.recalibration")


class _Stopped(Exception):
    """The process is stopping: the recalibration in hand is given back, queued."""


class RecalibrationWorker:
    """Queues recalibrations and runs the one this process holds the lease of."""

    def __init__(self, source: IdentifierSource, store: Store, settings: Settings) -> None:
        self.source, self.store, self.settings = source, store, settings
        self.owner = process_name()
        self.lease_s = settings.job_lease_seconds
        self._wake, self._stop = threading.Event(), threading.Event()
        self._thread: threading.Thread | None = None
        self._current: int | None = None
        self._done = 0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="barkid-recalibration", daemon=True)
        self._thread.start()
        threading.Thread(target=self._heartbeat, name="barkid-recalibration-lease", daemon=True).start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop looking for work; a recalibration in hand gives its lease back after its photo."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def request(self, trigger: str) -> dict:
        """Queue a recalibration (`trigger`: who asked) and wake the thread; RecalibrationRunning
        when one is queued or running."""
        record = request_recalibration(self.store, trigger, self.settings.recalibration_sample)
        self._wake.set()
        return record

    def after_bulk_job(self, job_id: int) -> None:
        """Queue a recalibration when the bulk job `job_id` left the calibration stale (and the
        setting allows it); nothing when one is already queued or running."""
        if self.settings.recalibration == "off":
            return
        identifier = self.source.try_identifier()
        if identifier is None:
            return
        threshold, source = identifier.current_threshold()
        if not calibration_staleness(self.store, identifier.index.ntotal, source)["calibration_stale"]:
            return
        try:
            self.request(f"enrollment job {job_id}")
            log.info("enrollment job %s left the calibration stale (threshold %g): recalibration queued",
                     job_id, threshold)
        except RecalibrationRunning:
            pass

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                claimed = claim_recalibration(self.store, self.owner, self.lease_s)
                if claimed is None:
                    self._wake.wait(max(self.settings.job_poll_seconds, 1.0))
                    self._wake.clear()
                    continue
                self._work(*claimed)
            except Exception:  # keep the thread alive; the row says why when it failed
                log.exception("recalibration worker error")
                self._stop.wait(self.settings.job_poll_seconds)

    def _work(self, recalibration_id: int, sample: int) -> None:
        identifier = self.source.try_identifier()
        if identifier is None:  # no model yet: the row stays queued for when there is one
            release_recalibration(self.store, recalibration_id, self.owner)
            self._stop.wait(self.settings.job_poll_seconds * 4)
            return
        self._current, self._done = recalibration_id, 0
        precedence = "replace" if self.settings.recalibration == "replace" else "raise"
        try:
            record = recalibrate(identifier, sample=sample, precedence=precedence, on_progress=self._progress)
            record.pop("impostor_scores", None)
            finish_recalibration(self.store, recalibration_id, self.owner, result=record)
            log.info("recalibration %s done: threshold %g, tree margin %g", recalibration_id, record["threshold"],
                     record["min_margin"])
        except _Stopped:  # another process (or this one, restarted) runs it again
            release_recalibration(self.store, recalibration_id, self.owner)
        except Exception as error:
            log.exception("recalibration %s failed", recalibration_id)
            finish_recalibration(self.store, recalibration_id, self.owner, error=f"{type(error).__name__}: {error}")
        finally:
            self._current = None

    def _progress(self, done: int) -> None:
        self._done = done
        if self._stop.is_set():
            raise _Stopped

    def _heartbeat(self) -> None:
        """Renew the lease of the recalibration in hand, with its progress, every third of the lease."""
        while not self._stop.wait(self.lease_s / 3):
            current = self._current
            if current is None:
                continue
            try:
                if not renew_recalibration(self.store, current, self.owner, self.lease_s, done=self._done):
                    log.warning("recalibration %s: lease lost to another process", current)
            except Exception:  # a database hiccup: the next beat tries again
                log.exception("renewing the lease of recalibration %s", current)
