"""The running service's state: settings, store, metrics, the identifier and bulk enrollment.

One `Service` per app (kept on `app.state.service`); the routes reach it through `app.deps`. The
identifier is opened at start and, while the database has no vocabulary yet, again on each use, so a
vocabulary built later (`barkid index vocab`) is picked up without a restart.
"""

from __future__ import annotations

import logging
import os
import threading

from app.jobs.bulk_enrollment import BulkEnrollment
from app.prometheus import Metrics
from app.settings import Settings
from indexer.core.signatures import BackendUnavailable
from indexer.serving.admission import SignatureSlots
from indexer.serving.backends import ServedDescriptors, resolve_descriptors
from indexer.serving.enrollment_jobs import active_job_count
from indexer.serving.errors import NotReady
from indexer.serving.housekeeping import sweep
from indexer.serving.identifier import Identifier
from indexer.serving.photo_checks import PHOTO_LIMITS
from indexer.store.database import Store

log = logging.getLogger("barkid.app")

# Every file and folder the service creates is its owner's alone (database, index, photos: 0600 / 0700).
SERVICE_UMASK = 0o077


class ServiceUnavailable(RuntimeError):
    """The identifier cannot be opened (no vocabulary yet, model weights missing): answered 503."""


class Service:
    """Everything one running app owns; created by `create_app`, started by its lifespan."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._backends: ServedDescriptors | None = None  # resolved once (loading an ONNX model is not free)
        self.metrics = Metrics()
        self.signature_slots = SignatureSlots(settings.signature_slots, settings.signature_queue,
                                              settings.busy_retry_after_s)
        self.store: Store | None = None
        self.bulk: BulkEnrollment | None = None
        self.startup_notes: list[str] = []
        self._identifier: Identifier | None = None
        self._identifier_error: str | None = "not started"
        self._open_lock = threading.Lock()

    # ------------------------------------------------------------------ life cycle
    def open_store(self) -> Store:
        """Set the umask (files 0600, folders 0700), create the data dir, run `alembic upgrade
        head`, connect."""
        os.umask(SERVICE_UMASK)
        self.settings.data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        self.store = Store(self.settings.resolved_database_url, self.settings.data_dir, upgrade=True)
        return self.store

    def start_bulk_enrollment(self) -> None:
        """Resume or fail the bulk jobs a previous process left (notes in `startup_notes`), sweep
        what a crash left behind (`housekeeping.sweep`), then start the enrollment worker."""
        assert self.store is not None, "open_store first"
        self.bulk = BulkEnrollment(self, self.store, self.settings, self.metrics)
        self.startup_notes.extend(self.bulk.recover())
        counts = sweep(self.store)
        self.startup_notes.append("start-up sweep: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        self.bulk.start()

    def close(self) -> None:
        if self._identifier is not None:
            try:
                self._identifier.flush()
            except Exception:  # the index is derived data: the next start rebuilds it
                log.exception("could not save the BoW index on shutdown")
        if self.store is not None:
            self.store.dispose()

    def active_jobs(self) -> int:
        """Bulk enrollment jobs queued or running."""
        return 0 if self.store is None else active_job_count(self.store)

    # ------------------------------------------------------------------ identifier
    @property
    def identifier_error(self) -> str | None:
        """Why there is no identifier (None once it is open)."""
        return self._identifier_error

    def try_identifier(self) -> Identifier | None:
        """The identifier, opening it if needed; None (and `identifier_error` set) when it cannot open."""
        if self._identifier is not None:
            return self._identifier
        with self._open_lock:
            if self._identifier is None and self.store is not None:
                try:
                    if self._backends is None:
                        self._backends = resolve_descriptors(self.settings.descriptor, self.settings.precision,
                                                             self.settings.weights_dir)
                    self._identifier = Identifier.open(
                        self.store,
                        backend=self._backends.backend,
                        companion=self._backends.companion,
                        candidates=self.settings.candidates,
                        threshold=self.settings.threshold,
                        radius_km=self.settings.radius_km,
                        gv_alpha=self.settings.gv_alpha,
                        gv_rho=self.settings.gv_rho,
                        query_max_side=self.settings.query_max_side,
                        gv_threads=self.settings.gv_threads,
                        similarity_tolerance=self.settings.similarity_tolerance,
                        prefilter=self.settings.prefilter,
                        photo_limits=PHOTO_LIMITS if self.settings.photo_checks else None,
                        check_model=self.settings.check_model,
                    )
                except (NotReady, BackendUnavailable) as exc:
                    self._identifier_error = str(exc)
                    return None
                self._identifier_error = None
                consistency = self._identifier.last_consistency
                if consistency is not None:
                    note = "index rebuilt: " + consistency.reason if consistency.rebuilt else "index consistent"
                    self.startup_notes.append(note)
                    log.info("BoW index: %s", note)
        return self._identifier

    def identifier(self) -> Identifier:
        """The identifier; ServiceUnavailable with the reason when it cannot be opened."""
        identifier = self.try_identifier()
        if identifier is None:
            raise ServiceUnavailable(f"the identification model is not ready: {self._identifier_error}")
        return identifier
