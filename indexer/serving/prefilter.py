"""The pre-filter of one identifier: which enrolled photos GV sees (`PREFILTERS`).

- ``votes`` (the default): descriptor votes (`indexer.store.vote_index`), which find a surface
  under another light among thousands of look-alike photos where the bag of words ranks by light
  (docs/decisions/registry-prefilter.md); SIFT's rows vote in RootSIFT's space
  (`vote_index.vote_space`: more of a side-lit query's neighbours are its own bark's);
- ``raw-votes``: the same votes over the rows as stored (SIFT's as SIFT's);
- ``bow``: the FAISS BoW search alone.

The vote index is derived data beside the BoW index (``<db>.votes.faiss``). It follows the
database lazily: when the database generation moved (an enrollment or deletion, here or in
another process) the next query, or the end of a bulk batch, brings it up by the difference of
photo sets, reading only the photos added. It is saved after a rebuild and after catch-ups that
added at least ``SAVE_EVERY`` photos since the last save; a file left behind catches up by the
same difference when loaded, so a crash costs time, never a photo.

A file that wants a rebuild is rebuilt from the database before the first answer (``rebuild=
"blocking"``, the library's default) or, for the service (``"background"``), on a thread while it
answers (`vote_rebuild`): meanwhile a file of an older rule's lists serves as it is (caught up;
``serving: previous-lists``), and with no usable file the bag of words gives the candidates
(``serving: bow``; `search` returns None).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np

from indexer.serving.storage_full import storage_full_guard
from indexer.serving.vote_rebuild import POLL_S, REBUILD_MODES, RETRY_S, BackgroundBuild, build_lock_path
from indexer.store.database import Store
from indexer.store.vote_index import (
    Progress,
    VoteIndex,
    VoteIndexCorrupt,
    Votes,
    catch_up,
    rebuild_from_database,
    vote_space,
)

log = logging.getLogger("barkid.prefilter")

PREFILTERS = ("votes", "raw-votes", "bow")
VOTE_PREFILTERS = ("votes", "raw-votes")


def prefilter_space(prefilter: str, descriptor_model: str) -> str | None:
    """The vote space of a pre-filter for a model's rows (None: no votes, the bag of words)."""
    if prefilter not in VOTE_PREFILTERS:
        return None
    return vote_space(descriptor_model, mapped=prefilter == "votes")


SAVE_EVERY = 500


def votes_file(path: Path, prefilter: str) -> Path:
    """The vote index file of a pre-filter: `path` (``<name>.votes.faiss``) for ``votes``, its
    sibling ``<name>.raw-votes.faiss`` for ``raw-votes`` (so both can be compared on one database
    without rebuilding each other's file)."""
    path = Path(path)
    if prefilter != "raw-votes":
        return path
    return path.with_name(path.name.removesuffix(".votes.faiss").removesuffix(".faiss") + ".raw-votes.faiss")


class VotesNotBuilt(RuntimeError):
    """The vote index being built is not in yet and its last attempt failed (tried again later)."""


class VotePrefilter:
    """The vote index of one descriptor model, kept in step with the database (`index`: the one
    served; None while the bag of words serves in its place)."""

    def __init__(self, store: Store, descriptor_model: str, dim: int, path: Path | None = None,
                 space: str = "raw", also: tuple[Path, ...] = (), *, rebuild: str = "blocking",
                 on_progress: Progress | None = None, retry_s: float = RETRY_S, poll_s: float = POLL_S) -> None:
        if rebuild not in REBUILD_MODES:
            raise ValueError(f"rebuild must be one of {', '.join(REBUILD_MODES)}, got {rebuild!r}")
        self.store = store
        self.descriptor_model = descriptor_model
        self.space = space
        self.dim = int(dim)
        self.rebuild = rebuild
        self.path = Path(path) if path is not None else store.votes_path
        self.lock = threading.Lock()
        self._unsaved = 0
        self.save_error: str | None = None
        self.wanted: str | None = None  # why a replacement is being built (None: none)
        self.builder = BackgroundBuild(build_lock_path(self.path), build=self._build, found=self._found,
                                       install=self._install, on_progress=on_progress, retry_s=retry_s,
                                       poll_s=poll_s)
        self._stamp = self._sidecar_stamp()
        index, reason = self._load((self.path, *map(Path, also)))
        self.index: VoteIndex | None = index
        if index is None and rebuild == "blocking":
            log.info("vote index %s: built from the database", self.path)
            self.index = self._build(on_progress)
            self._unsaved = SAVE_EVERY
        elif index is not None and index.path != self.path:  # another pre-filter's file: saved as this one's
            index.path, self._unsaved = self.path, SAVE_EVERY
        if reason is not None and rebuild == "background":
            self._start(reason)
        self.refresh()

    @property
    def serving(self) -> str:
        """What gives the candidates: ``votes``, ``previous-lists`` (a file of an older rule's
        lists while its replacement is built) or ``bow`` (no usable file yet)."""
        if self.index is None:
            return "bow"
        return "previous-lists" if self.wanted is not None else "votes"

    def _load(self, paths: tuple[Path, ...]) -> tuple[VoteIndex | None, str | None]:
        """(index, why it wants a rebuild): the first file of `paths` that holds a vote index of
        this dimension, space and model (`also`: files of the other vote pre-filter, e.g. the raw
        ``barkid.votes.faiss`` a service saved before vote spaces, which ``raw-votes`` takes over
        instead of rebuilding). A file whose lists the rule would rebuild (`needs_rebuild`) is
        returned with its reason only in the background mode (served until its replacement is in);
        (None, reason): no usable file."""
        reasons, previous = [], None
        for path in dict.fromkeys(paths):
            try:
                index = self._usable(VoteIndex.load(path))
                if not index.needs_rebuild():
                    return index, None
                reason = f"{index.nlist} lists where {index.ntotal} descriptors want {index.nlist_for(index.ntotal)}"
                log.info("vote index %s: %s", path, reason)
                if previous is None and self.rebuild == "background":
                    previous = index, f"lists of an older rule: {reason}"
                reasons.append(reason)
            except (FileNotFoundError, VoteIndexCorrupt) as error:
                log.info("vote index %s: %s", path, error)
                reasons.append(str(error))
        return previous if previous is not None else (None, "; ".join(reasons))

    def _usable(self, index: VoteIndex) -> VoteIndex:
        """`index` if it is of this dimension, space and model; else VoteIndexCorrupt saying why."""
        if index.dim != self.dim:
            raise VoteIndexCorrupt(f"dimension {index.dim} != {self.dim}")
        if index.space != self.space:
            raise VoteIndexCorrupt(f"vote space {index.space} != {self.space}")
        if index.tag != self.descriptor_model:
            raise VoteIndexCorrupt(f"descriptors of {index.tag!r}, not {self.descriptor_model!r}")
        return index

    # ------------------------------------------------------------ the replacement (`vote_rebuild`)
    def _start(self, reason: str) -> None:
        self.wanted = reason
        self.builder.start(reason)

    def _build(self, progress: Progress | None) -> VoteIndex:
        """A new index from every enrolled descriptor of the model (`rebuild_from_database`)."""
        return rebuild_from_database(VoteIndex(self.dim, self.path, space=self.space), self.store,
                                     self.descriptor_model, progress=progress)

    def _sidecar_stamp(self) -> tuple[int, int, int] | None:
        try:
            info = self.path.with_name(self.path.name + ".json").stat()
        except FileNotFoundError:
            return None
        return info.st_mtime_ns, info.st_size, info.st_ino

    def _found(self) -> VoteIndex | None:
        """The file another process saved since this one last looked, if it is usable as it is."""
        stamp = self._sidecar_stamp()
        if stamp is None or stamp == self._stamp:
            return None
        self._stamp = stamp
        try:
            index = self._usable(VoteIndex.load(self.path))
        except (FileNotFoundError, VoteIndexCorrupt) as error:
            log.info("vote index %s: %s", self.path, error)
            return None
        return None if index.needs_rebuild() else index

    def _install(self, index: VoteIndex, built: bool) -> None:
        """Serve `index`: caught up under the lock with what was enrolled or deleted since it was
        read, saved when built here (under the build lock), then swapped in."""
        with self.lock:
            added, removed = catch_up(index, self.store, self.descriptor_model, rebuild=False)
            self.index, self.wanted = index, None
            self._unsaved = SAVE_EVERY if built else added + removed
            if built:
                self._save()
            self._stamp = self._sidecar_stamp()
            if index.needs_rebuild():  # outgrown again while it was built
                self._start("the index outgrew its lists while it was built")
        with self.builder.changed:
            self.builder.changed.notify_all()

    def wait_built(self, timeout: float | None = None) -> None:
        """Block while a replacement is being built (a calibration scores what the votes find, not
        the bag of words in their place); VotesNotBuilt when its next attempt fails or `timeout`
        passes first."""
        deadline = None if timeout is None else time.monotonic() + timeout
        seen = self.builder.failures
        with self.builder.changed:
            while self.wanted is not None:
                state = self.builder.state
                if self.builder.failures > seen:
                    raise VotesNotBuilt(f"the vote index is not built: {None if state is None else state.error}")
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise VotesNotBuilt(f"the vote index is still being built after {timeout} s")
                self.builder.changed.wait(left if left is not None else 1.0)

    def close(self) -> None:
        """Stop a build under way (nothing is saved of it)."""
        self.builder.stop()

    # ------------------------------------------------------------ serving
    def refresh(self) -> tuple[int, int]:
        """Catch up with the database if its generation moved; returns (photos added, removed)."""
        index = self.index
        if index is None:
            return 0, 0
        if self.store.index_generation() == index.generation and index.tag == self.descriptor_model:
            if self._unsaved >= SAVE_EVERY:
                with self.lock:
                    self._save()
            return 0, 0
        with self.lock:
            index = self.index
            before = index.kind, index.nlist
            added, removed = catch_up(index, self.store, self.descriptor_model, rebuild=self.rebuild == "blocking")
            self._unsaved += added + removed
            if self.rebuild == "background" and index.needs_rebuild() and self.wanted is None:
                self._start(f"the index outgrew its lists: {index.nlist} lists for {index.ntotal} descriptors")
            if self._unsaved >= SAVE_EVERY or (index.kind, index.nlist) != before:
                self._save()
            return added, removed

    def _save(self) -> None:
        """Save the served index (caller holds the lock); not while its replacement is built, whose
        save then replaces the file."""
        if self.index is None or self.wanted is not None:
            return
        try:
            with storage_full_guard("the vote index"):
                self.index.save(self.path)
            self._unsaved, self.save_error = 0, None
        except Exception as error:  # the index in memory stays right; a later save catches the file up
            log.warning("vote index not saved: %s", error)
            self.save_error = f"{type(error).__name__}: {error}"

    def search(self, descriptors: np.ndarray, k: int, admissible: np.ndarray | None = None) -> Votes | None:
        """The `k` photos with most votes of the query descriptors (n, d) (`VoteIndex.search`);
        `admissible` image ids (m,) restrict the neighbour search itself (a geo radius, a tree
        left out), so a photo outside them takes no neighbour place. None while no vote index
        serves (its replacement is being built): the caller searches the bag of words."""
        self.refresh()
        index = self.index
        return None if index is None else index.search(descriptors, k, admissible)

    def status(self) -> dict:
        """What serves (`serving`), what is being built (`building`: `vote_rebuild.RebuildState`,
        or None) and the served index's kind, space, lists, descriptors, photos and generation."""
        index = self.index
        served = {"kind": None, "space": self.space, "nlist": None, "descriptors": 0, "photos": 0,
                  "generation": None} if index is None else {
            "kind": index.kind, "space": index.space, "nlist": index.nlist, "descriptors": index.ntotal,
            "photos": len(index.image_ids()), "generation": index.generation}
        return {"serving": self.serving, "building": None if self.wanted is None else self.builder.status(),
                "rebuild": self.rebuild, "save_error": self.save_error, **served}
