"""A replacement vote index built on a thread of its own while the service answers.

`VotePrefilter` with ``rebuild="background"`` hands a file that wants a rebuild (another vote
space or dimension, lost, damaged, lists of an older rule) to a `BackgroundBuild`: of the
processes sharing the data dir, the one that holds the file's advisory build lock (`BuildLock`,
``flock`` on ``<votes file>.build-lock``, released by the kernel when its holder dies) builds it
from the database; the others keep serving what they have and take the file once its holder has
saved it (its sidecar changes). A failed attempt is logged, kept in `RebuildState.error` and tried
again after a back-off that doubles up to `RETRY_MAX_S`. docs/decisions/registry-prefilter.md.
"""

from __future__ import annotations

import fcntl
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

import faiss

from indexer.store.vote_index import Progress, VoteIndex

log = logging.getLogger("barkid.prefilter")

REBUILD_MODES = ("blocking", "background")
RETRY_S = 30.0  # the first back-off after a failed build; it doubles up to RETRY_MAX_S
RETRY_MAX_S = 960.0
POLL_S = 2.0  # how often a process whose file another process builds looks for the saved file


def build_lock_path(votes: Path) -> Path:
    """``<votes file>.build-lock``: held by the one process building that file."""
    return votes.with_name(votes.name + ".build-lock")


class BuildLock:
    """An exclusive advisory lock on a file, taken without waiting: one holder among the
    processes (and among the open locks of one process) at a time."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd: int | None = None

    def acquire(self) -> bool:
        """Take the lock if free; False when another holds it."""
        if self._fd is not None:
            return True
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        self._fd = fd
        return True

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing releases the lock
            self._fd = None


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


@dataclass
class RebuildState:
    """What /readyz says of a replacement being built: why, since when, photos added of the
    photos to add (None until the adds start, after the lists are trained), the last failed
    attempt's error, attempts, and whether another process holds the build (`waiting`)."""

    reason: str
    started: str
    photos_done: int = 0
    photos_total: int | None = None
    error: str | None = None
    attempts: int = 0
    waiting: bool = False

    def progress(self, done: int, total: int) -> None:
        self.photos_done, self.photos_total = int(done), int(total)


class BackgroundBuild:
    """Gets a usable vote index on a thread: `found()` (the file another process saved, or None),
    else `build(progress)` under the build lock; then `install(index, built)` serves it."""

    def __init__(self, lock_path: Path, *, build: Callable[[Progress], VoteIndex],
                 found: Callable[[], VoteIndex | None], install: Callable[[VoteIndex, bool], None],
                 on_progress: Progress | None = None, retry_s: float = RETRY_S, poll_s: float = POLL_S) -> None:
        self.lock = BuildLock(lock_path)
        self._build, self._found, self._install = build, found, install
        self.on_progress = on_progress  # also told each step (done, total): a hook of the caller's
        self.retry_s, self.poll_s = float(retry_s), float(poll_s)
        self.state: RebuildState | None = None
        self.changed = threading.Condition()  # notified when an attempt ends (served or failed)
        self.failures = 0  # attempts that failed, of this object's life
        # OpenMP's thread count is a per-thread setting: the build runs with its creator's (one
        # FAISS thread in the service, `Identifier.open`), not every core of a new thread's default.
        self.threads = faiss.omp_get_max_threads()
        self._stop = threading.Event()
        self._guard = threading.Lock()  # start and the thread's end
        self._again: str | None = None  # a build asked for while one was under way
        self._thread: threading.Thread | None = None

    def start(self, reason: str) -> None:
        """Build a replacement (`reason`: why); one asked for while one is under way follows it."""
        with self._guard:
            if self._thread is not None:
                self._again = self._again or reason
                return
            log.warning("vote index: %s; building a replacement while the service answers", reason)
            self.state = RebuildState(reason=reason, started=utc_now())
            self._thread = threading.Thread(target=self._run, name="vote-rebuild", daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        thread = self._thread
        if thread is not None:
            thread.join(timeout)

    def status(self) -> dict | None:
        state = self.state
        return None if state is None else asdict(state)

    def _run(self) -> None:
        faiss.omp_set_num_threads(self.threads)
        while True:
            self._until_installed()
            with self._guard:
                if self._again is None or self._stop.is_set():
                    self.state, self._thread = None, None
                    break
                self.state, self._again = RebuildState(reason=self._again, started=utc_now()), None
        self._notify()

    def _until_installed(self) -> None:
        """Attempts, a back-off after each failure, until an index is installed or `stop`."""
        delay = self.retry_s
        while not self._stop.is_set():
            try:
                if self._attempt():
                    return
            except Exception as error:  # logged, reported, tried again: never the service's end
                if self._stop.is_set():
                    return
                log.exception("vote index build failed; trying again in %g s", delay)
                assert self.state is not None
                self.state.error = f"{type(error).__name__}: {error}"
                self.failures += 1
                self._notify()
                self._stop.wait(delay)
                delay = min(delay * 2, RETRY_MAX_S)

    def _attempt(self) -> bool:
        """One look or build: True once an index is installed."""
        state = self.state
        assert state is not None
        if not self.lock.acquire():
            state.waiting = True  # another process builds this file: take it when saved
            index = self._found()
            if index is None:
                self._stop.wait(self.poll_s)
                return False
            self._install(index, False)
            return True
        try:
            state.waiting = False
            index = self._found()  # saved by another process just before the lock came free
            built = index is None
            if built:
                state.attempts += 1
                started = time.monotonic()
                index = self._build(self._progress)
                log.info("vote index built from the database: %d photos in %.1f s", len(index.image_ids()),
                         time.monotonic() - started)
            self._install(index, built)
            return True
        finally:
            self.lock.release()

    def _progress(self, done: int, total: int) -> None:
        if self._stop.is_set():
            raise RuntimeError("stopped")
        assert self.state is not None
        self.state.progress(done, total)
        if self.on_progress is not None:
            self.on_progress(done, total)

    def _notify(self) -> None:
        with self.changed:
            self.changed.notify_all()
