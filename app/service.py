"""The running service's state: settings, store, metrics, the identifier and bulk enrollment.

One `Service` per app (kept on `app.state.service`); the routes reach it through `app.deps`. The
identifier is opened at start and, while the database has no vocabulary yet, again on each use, so a
vocabulary built later (`barkid index vocab`) is picked up without a restart; each use also reads
which model the settings table names (`model_switch`), so a model switch made by any process is
served from the next request on.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from typing import Any

from app.jobs.bulk_enrollment import BulkEnrollment
from app.model_upgrade import ModelUpgrades
from app.prometheus import Metrics
from app.settings import Settings
from indexer.core.signatures import BackendUnavailable
from indexer.serving.admission import SignatureSlots
from indexer.serving.backends import ServedDescriptors
from indexer.serving.companion import companion_plan_of
from indexer.serving.enrollment_jobs import active_job_count
from indexer.serving.errors import NotReady
from indexer.serving.housekeeping import sweep
from indexer.serving.identifier import Identifier
from indexer.serving.model_switch import model_spec, scoring_model_of, served_model, spec_descriptors
from indexer.serving.photo_checks import PHOTO_LIMITS
from indexer.serving.query_scale import parse_factors, parse_tilts
from indexer.store.database import Store, model_index_path

log = logging.getLogger("barkid.app")

# Every file and folder the service creates is its owner's alone (database, index, photos: 0600 / 0700).
SERVICE_UMASK = 0o077


class ServiceUnavailable(RuntimeError):
    """The identifier cannot be opened (no vocabulary yet, model weights missing): answered 503."""


class Service:
    """Everything one running app owns; created by `create_app`, started by its lifespan."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        # Backends per served model, resolved once (loading an ONNX model is not free).
        self._backends: dict[str, ServedDescriptors] = {}
        self._spec: dict[str, Any] | None = None  # the model of `_identifier` (`model_switch.model_spec`)
        self._previous: tuple[dict[str, Any], Identifier] | None = None  # served before the last switch
        self.upgrades = ModelUpgrades(self)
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
        counts = sweep(self.store, grace_s=self.settings.orphan_grace_s)
        self.startup_notes.append("start-up sweep: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        self.bulk.start()

    def close(self) -> None:
        self.upgrades.close()
        if self._identifier is not None:
            try:
                self._identifier.flush()
            except Exception:  # the index is derived data: the next start rebuilds it
                log.exception("could not save the BoW index on shutdown")
            if self._identifier.votes is not None:
                self._identifier.votes.close()  # a vote index build under way stops unsaved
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

    def served_spec(self) -> dict[str, Any]:
        """The model to serve: the one the settings table names (`model_switch.served_model`, a
        switch every process sees), else this service's `descriptor` setting."""
        named = served_model(self.store) if self.store is not None else None
        return named or model_spec(self.settings.descriptor, self.settings.precision, self.settings.weights_dir)

    def open_identifier_for(self, spec: dict[str, Any]) -> Identifier:
        """An identifier of the model `spec` with this service's settings. A model other than the
        `descriptor` setting's keeps its BoW and vote index in files of its own
        (`database.model_index_path`), so that two models' identifiers can be open at once."""
        assert self.store is not None, "open_store first"
        key = json.dumps(spec, sort_keys=True)
        if key not in self._backends:
            self._backends[key] = spec_descriptors(spec)
        backends = self._backends[key]
        own = spec == model_spec(self.settings.descriptor, self.settings.precision, self.settings.weights_dir)
        identifier = Identifier.open(
            self.store, backend=backends.backend, companion=backends.companion,
            index_path=None if own else model_index_path(self.store.index_path, scoring_model_of(backends)),
            candidates=self.settings.candidates, threshold=self.settings.threshold,
            radius_km=self.settings.radius_km, gv_alpha=self.settings.gv_alpha, gv_rho=self.settings.gv_rho,
            query_max_side=self.settings.query_max_side, gv_threads=self.settings.gv_threads,
            similarity_tolerance=self.settings.similarity_tolerance, prefilter=self.settings.prefilter,
            photo_limits=PHOTO_LIMITS if self.settings.photo_checks else None, check_model=self.settings.check_model,
            companion_plan=companion_plan_of(self.settings), votes_rebuild=self.settings.votes_rebuild)
        identifier.query_rescale = parse_factors(self.settings.query_rescale)
        identifier.query_tilts = parse_tilts(self.settings.query_tilts)
        return identifier

    def adopt_identifier(self, spec: dict[str, Any], identifier: Identifier) -> None:
        """Serve `identifier` (of the model `spec`, opened by a model upgrade) from now on: one
        reference swapped, so a request holds one model's identifier from start to end."""
        with self._open_lock:
            self._swap(spec, identifier)

    def _swap(self, spec: dict[str, Any], identifier: Identifier) -> None:
        """Serve `identifier` from now on; the one it replaces is kept (index saved) for a rollback."""
        old = self._identifier
        if old is not None and old is not identifier and self._spec is not None:
            old.flush()
            self._previous = (self._spec, old)
        self._identifier, self._spec, self._identifier_error = identifier, spec, None

    def try_identifier(self) -> Identifier | None:
        """The identifier of the model to serve (`served_spec`), opening it if needed (also after a
        model switch); None (and `identifier_error` set) when it cannot open. While a switched-to
        model cannot open, the identifier open before keeps serving."""
        try:
            wanted = self.served_spec() if self.store is not None else None
        except Exception:  # the database is unreachable: keep what is open (readiness says why)
            wanted = self._spec
        if self._identifier is not None and wanted == self._spec:
            return self._identifier
        with self._open_lock:
            if self.store is not None and (self._identifier is None or wanted != self._spec):
                try:
                    previous = self._previous
                    opened = (previous[1] if previous is not None and previous[0] == wanted
                              else self.open_identifier_for(wanted))
                except (NotReady, BackendUnavailable, ValueError) as exc:
                    self._identifier_error = str(exc)
                    if self._identifier is not None:
                        log.error("cannot serve the switched-to model %s: %s", wanted, exc)
                    return self._identifier
                self._swap(wanted, opened)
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
