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
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import numpy as np

from indexer.serving.storage_full import storage_full_guard
from indexer.store.database import Store
from indexer.store.vote_index import VoteIndex, VoteIndexCorrupt, Votes, catch_up, rebuild_from_database, vote_space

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


class VotePrefilter:
    """The vote index of one descriptor model, kept in step with the database."""

    def __init__(self, store: Store, descriptor_model: str, dim: int, path: Path | None = None,
                 space: str = "raw", also: tuple[Path, ...] = ()) -> None:
        self.store = store
        self.descriptor_model = descriptor_model
        self.space = space
        self.path = Path(path) if path is not None else store.votes_path
        self.lock = threading.Lock()
        self._unsaved = 0
        self.index = self._load(dim, (self.path, *map(Path, also)))
        if self.index is None:
            self.index = VoteIndex(dim, self.path, space=space)
            rebuild_from_database(self.index, store, descriptor_model)
            self._unsaved = SAVE_EVERY
        elif self.index.path != self.path:  # taken over from another pre-filter's file: saved as this one's
            self.index.path, self._unsaved = self.path, SAVE_EVERY
        self.refresh()

    def _load(self, dim: int, paths: tuple[Path, ...]) -> VoteIndex | None:
        """The first file of `paths` that holds a vote index of this dimension and space (`also`:
        files of the other vote pre-filter, e.g. the raw ``barkid.votes.faiss`` a service saved
        before vote spaces, which ``raw-votes`` takes over instead of rebuilding); None: none."""
        for path in dict.fromkeys(paths):
            try:
                index = VoteIndex.load(path)
                if index.dim != dim:
                    raise VoteIndexCorrupt(f"dimension {index.dim} != {dim}")
                if index.space != self.space:
                    raise VoteIndexCorrupt(f"vote space {index.space} != {self.space}")
                if index.needs_rebuild():  # lists of an older rule (or size) that this one rebuilds
                    raise VoteIndexCorrupt(f"{index.nlist} lists where {index.ntotal} descriptors want "
                                           f"{index.nlist_for(index.ntotal)}")
                return index
            except (FileNotFoundError, VoteIndexCorrupt) as error:
                log.info("vote index %s: %s", path, error)
        log.info("vote index %s: built from the database", self.path)
        return None

    def refresh(self) -> tuple[int, int]:
        """Catch up with the database if its generation moved; returns (photos added, removed)."""
        if self.store.index_generation() == self.index.generation and self.index.tag == self.descriptor_model:
            if self._unsaved >= SAVE_EVERY:
                with self.lock:
                    self._save()
            return 0, 0
        with self.lock:
            before = self.index.kind, self.index.nlist
            added, removed = catch_up(self.index, self.store, self.descriptor_model)
            self._unsaved += added + removed
            if self._unsaved >= SAVE_EVERY or (self.index.kind, self.index.nlist) != before:
                self._save()
            return added, removed

    def _save(self) -> None:
        try:
            with storage_full_guard("the vote index"):
                self.index.save(self.path)
            self._unsaved = 0
        except Exception as error:  # the index in memory stays right; a later save catches the file up
            log.warning("vote index not saved: %s", error)

    def search(self, descriptors: np.ndarray, k: int, admissible: np.ndarray | None = None) -> Votes:
        """The `k` photos with most votes of the query descriptors (n, d) (`VoteIndex.search`);
        `admissible` image ids (m,) restrict the neighbour search itself (a geo radius, a tree
        left out), so a photo outside them takes no neighbour place."""
        self.refresh()
        return self.index.search(descriptors, k, admissible)

    def status(self) -> dict:
        return {"kind": self.index.kind, "space": self.index.space, "nlist": self.index.nlist,
                "descriptors": self.index.ntotal, "photos": len(self.index.image_ids()),
                "generation": self.index.generation}
