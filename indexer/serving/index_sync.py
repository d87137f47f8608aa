"""The FAISS BoW index of one identifier, kept in step with the database.

The database is the source of truth; every committed change of the enrolled set bumps its
``index_generation``. The in-memory index then takes the change and the new generation and is
saved atomically (temp file, fsync, rename); in a ``batch()`` the save happens once at the end.
An index behind the database (another process enrolled or deleted) catches up by the index
change log (`indexer.store.index_changes`): only the photos added or removed since are read, and
the file is saved every `SAVE_EVERY` photos so caught up (or at the next own write). Where the log
cannot say what changed, and for a stale or unreadable file, `ensure_consistent` rebuilds the index
from the database.

A save that meets a full disk leaves the previous file intact (the durable write removes its
temporary file) and raises `StorageFull` from `apply` / `flush` / `rebuild`; the index in memory
stays current and is marked unsaved, so a later save (or the next start) catches the file up.
`ensure_consistent` never raises for a full disk: it serves the index rebuilt in memory.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from indexer.serving.storage_full import is_storage_full, storage_full_guard
from indexer.store.bow_index import BowIndex, Consistency, catch_up, ensure_consistent, rebuild_from_database
from indexer.store.database import Store

log = logging.getLogger("barkid.index")

IndexChange = Callable[[BowIndex], object]
SAVE_EVERY = 500  # photos caught up from other processes' writes between saves of the file


class IndexSync:
    """The index of one (descriptor model, vocabulary) and the lock that serialises its writers.

    Writers (enrollment, deletion, reindex) hold `lock` around their commit and the index change;
    readers only take it when the database generation moved and the index must be refreshed.
    """

    def __init__(self, store: Store, index: BowIndex, *, dim: int, descriptor_model: str,
                 vocabulary_version: str, ivf_threshold: int) -> None:
        self.store = store
        self.index = index
        self.dim = int(dim)  # the vocabulary's k
        self.descriptor_model = descriptor_model
        self.vocabulary_version = vocabulary_version
        self.ivf_threshold = int(ivf_threshold)
        self.last_consistency: Consistency | None = None
        self.lock = threading.RLock()
        self._batch_depth = 0
        self._dirty = False
        self._caught_up_unsaved = 0
        # The last catch-up by the change log: generations behind, photos changed, milliseconds.
        self.last_catch_up: dict[str, float] | None = None

    @property
    def path(self) -> Path:
        """Where the index is saved (its own path, else the store's default beside the database)."""
        return self.index.path or self.store.index_path

    def ensure_consistent(self) -> Consistency:
        """Check the index against the database; rebuild it from the database when they differ."""
        with self.lock:
            try:
                if self._dirty:
                    self.flush()
                self.index, self.last_consistency = ensure_consistent(
                    self.store, self.dim, self.path, descriptor_model=self.descriptor_model,
                    vocabulary_version=self.vocabulary_version, ivf_threshold=self.ivf_threshold,
                    nprobe=self.index.nprobe)
            except Exception as error:
                if not is_storage_full(error):
                    raise
                log.warning("the index file cannot be saved (disk full); serving the index rebuilt in memory")
                self.index = self._rebuilt_in_memory()
                self._dirty = True
                self.last_consistency = Consistency(True, "rebuilt in memory: the disk is full, file not saved")
            return self.last_consistency

    def _rebuilt_in_memory(self) -> BowIndex:
        return rebuild_from_database(
            self.store, self.dim, self.path, descriptor_model=self.descriptor_model,
            vocabulary_version=self.vocabulary_version, ivf_threshold=self.ivf_threshold,
            nprobe=self.index.nprobe, save=False)

    def rebuild(self) -> None:
        """Rebuild the index from the database now and save it (StorageFull when the disk is
        full: the rebuilt index is then used unsaved)."""
        with self.lock:
            self.index = self._rebuilt_in_memory()
            self._dirty = True
            self._save()

    def refresh_if_stale(self) -> None:
        """Another process changed the enrolled set: bring the index up to the database, by the
        change log where it can say what changed, else by a rebuild."""
        if self.store.index_generation() == self.index.generation:
            return
        with self.lock:
            if self.store.index_generation() != self.index.generation and not self._catch_up():
                self.ensure_consistent()

    def _catch_up(self) -> bool:
        """Apply the change log to the index in memory; False when it cannot (rebuild instead)."""
        behind_from, started = self.index.generation, time.perf_counter()
        changed = catch_up(self.index, self.store, descriptor_model=self.descriptor_model,
                           vocabulary_version=self.vocabulary_version)
        if changed is None:
            return False
        self.last_catch_up = {"generations": self.index.generation - behind_from, "photos": changed,
                              "ms": round((time.perf_counter() - started) * 1000, 2)}
        self._caught_up_unsaved += changed
        if self.index.needs_rebuild():
            self.rebuild()
        elif self._caught_up_unsaved >= SAVE_EVERY and not self._batch_depth:
            self._save_quietly()
        else:
            self._dirty = True
        return True

    def _save_quietly(self) -> None:
        """Save a caught-up index; a full disk leaves it unsaved (the next save or start catches up)."""
        try:
            self._save()
        except Exception as error:
            if not is_storage_full(error):
                raise
            self._dirty = True

    @contextmanager
    def batch(self) -> Iterator[None]:
        """Defer index saves to the end of the block (bulk enrollment); the database still commits
        every image on its own, so a crash inside the block loses nothing acknowledged (the
        index is rebuilt from the database on the next start)."""
        with self.lock:
            self._batch_depth += 1
        try:
            yield
        finally:
            with self.lock:
                self._batch_depth -= 1
                if self._batch_depth == 0:
                    self.flush()

    def flush(self) -> None:
        """Save the index if it has unsaved changes (rebuilding it when its kind no longer fits)."""
        with self.lock:
            if self._dirty:
                self._save_or_rebuild()

    def apply(self, previous: int, generation: int, change: IndexChange) -> None:
        """After a committed change that moved the database generation previous -> generation:
        apply `change` to the in-memory index. If the database was at another generation than
        the index (another process changed the enrolled set meanwhile), re-check the whole index
        against the database instead, so its changes are not hidden behind a matching number."""
        in_step = previous == self.index.generation
        if not in_step and self.index.generation < previous and self._catch_up():
            # the log (which holds this change too) brought the index to the database
            self._dirty = True
            if not self._batch_depth:
                self._save_or_rebuild()
            return
        change(self.index)
        self.index.generation = generation
        if not in_step:
            self._dirty = False
            self.ensure_consistent()
        elif self._batch_depth:
            self._dirty = True
        else:
            self._save_or_rebuild()

    def _save_or_rebuild(self) -> None:
        if self.index.needs_rebuild():
            self.rebuild()  # flat grew past the IVF threshold, or IVF lists no longer fit n
        else:
            self._dirty = True
            self._save()

    def _save(self) -> None:
        with storage_full_guard("the BoW index"):
            self.index.save(self.path)
        self._dirty = False
        self._caught_up_unsaved = 0
