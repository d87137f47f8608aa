"""Descriptor votes: the pre-filter that still finds a surface under another light in a large registry.

A bag of words ranks photos by how alike their word histograms are, and a side-lit photo's
histogram is closer to other side-lit bark than to its own front-lit photos. Votes look at the
descriptors themselves: every enrolled descriptor of the served model sits in one FAISS index
(id = image_id << KEYPOINT_BITS | keypoint); each query descriptor takes its K + 1 nearest stored
descriptors and each of the first K votes for its photo with the LNBNN weight d_{K+1} − d_i
(HotSpotter's local naive-Bayes nearest neighbour: a match counts by how much nearer it is than
the background), a photo at most once per query descriptor. Photos rank by their summed votes.

Kinds: ``flat`` (exact L2, `IndexIDMap2(IndexFlatL2)`) while the index holds fewer than
``flat_max`` vectors; ``ivfpq`` beyond (FAISS ``IVF{nlist},PQ{m}``: nlist ≈ 4·√n, m bytes a
vector, trained on 39 enrolled descriptors a list, ``nprobe`` lists searched; from HNSW_LISTS
lists the lists are found through an HNSW graph of their centroids: 32,768 lists at 10⁵ photos
keep the search at ≈ 20,000 codes a query descriptor, docs/eval/vote_search_cost.md). The kind
and nlist are chosen by n at each (re)build; `needs_rebuild` says when n has outgrown them.

Vote space: the rows as stored (``raw``) or, for SIFT's rows, through RootSIFT's Hellinger
mapping (``rootsift``: l1-normalised square roots, `indexer.core.signatures.root_sift`) before they
enter the index and before a query searches it. Under a strong change of light the nearest
neighbours of SIFT's rows in that space belong to the right bark more often
(docs/eval/registry_vote_recall.md); the stored signatures are unchanged, only the index's copy
is mapped (`VOTE_SPACES`, `vote_space`).

The index is derived data like the BoW index: saved atomically with a JSON sidecar (generation,
kind, checksum) and an ``.npz`` of its photos and their descriptor counts; `catch_up` brings it to
the database by the difference of photo sets, reading only the descriptors of photos added.
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import math
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import faiss
import numpy as np
from sqlalchemy import select

from indexer.core.files import write_durable
from indexer.core.signatures import root_sift
from indexer.store.blobs import decode_descriptors
from indexer.store.database import Store
from indexer.store.faiss_files import ChecksumMismatch, read_checked_index, serialized_index
from indexer.store.index_changes import changes_since
from indexer.store.schema import SignatureBow, SignatureRecord

Progress = Callable[[int, int], None]  # (photos done, photos in all) of a rebuild's adds
KEYPOINT_BITS = 12  # up to 4,096 descriptors a photo
FORMAT = "barkid-vote-index/1"
DEFAULT_NEIGHBOURS = 5
DEFAULT_FLAT_MAX = 100_000
DEFAULT_PQ_M = 32
DEFAULT_NPROBE = 16
TRAIN_VECTORS = 200_000  # the least an IVF-PQ rebuild trains on
TRAIN_PER_LIST = 39  # FAISS wants ≥ 39 training points a list; a rebuild draws that many a list
TRAIN_VECTORS_MAX = 32_768 * TRAIN_PER_LIST  # the most (1,277,952: 654 MB a float32 copy)
HNSW_LISTS = 16_384  # from this many lists: HNSW coarse quantizer, two-level k-means
HNSW_NEIGHBOURS = 32  # links a list centroid keeps in the HNSW graph
HNSW_EF_SEARCH = 64  # candidates the HNSW quantizer keeps while it finds a descriptor's lists
PRECOMPUTED_TABLE_MAX_BYTES = 256 << 20  # IVF-PQ's per-list distance tables above: computed per probe
READ_CHUNK = 256  # photos whose descriptors are read and added at a time
EMPTY = object()  # `VoteIndex.selector`: no photo of the index is admissible
BITMAP_MAX_BYTES = 64 << 20  # a selector bitmap of up to 131,072 photo ids
NOT_BATCH_MAX = 65_536  # descriptors left out through IDSelectorNot of their batch
VOTE_SPACES = ("raw", "rootsift")
# Descriptor models whose rows the ``rootsift`` space maps: SIFT's own histograms, of grey or of
# the red chromaticity (sift-chroma's rows are the same kind of gradient histogram).
ROOTSIFT_ROWS = ("sift:", "sift-chroma:")
# FAISS's global cap (2 GB by default) on IVF-PQ's precomputed tables, nlist·m·256 floats: 1 GB
# at 32,768 lists of PQ32, so past this an index computes each probed list's table per query.
faiss.cvar.precomputed_table_max_bytes = PRECOMPUTED_TABLE_MAX_BYTES


def vote_space(descriptor_model: str, mapped: bool = True) -> str:
    """The space votes are searched in for a model's rows: ``rootsift`` for SIFT's rows when
    `mapped`, else ``raw`` (learned rows, and RootSIFT's rows, which already are in it)."""
    return "rootsift" if mapped and descriptor_model.startswith(ROOTSIFT_ROWS) else "raw"


def two_level_centroids(rows: np.ndarray, nlist: int, seed: int = 1234) -> np.ndarray:
    """(nlist, d) float32 k-means centroids of rows (t, d) in two levels: FAISS k-means of √nlist
    groups, then each group's rows into a share of the nlist in proportion to its rows (≥ 1 a
    non-empty group, largest remainders first) — ≈ nlist / √nlist times the one-level k-means'
    speed, for lists that only route a search."""
    groups = max(1, math.isqrt(nlist))
    coarse = faiss.Kmeans(rows.shape[1], groups, niter=20, seed=seed, max_points_per_centroid=2000,
                          min_points_per_centroid=1)
    coarse.train(rows)
    assigned = coarse.index.search(rows, 1)[1].ravel()
    sizes = np.bincount(assigned, minlength=groups)
    share = sizes * (nlist - np.count_nonzero(sizes)) / len(rows)
    counts = np.floor(share).astype(np.int64) + (sizes > 0)
    extra = nlist - int(counts.sum())
    counts[np.argsort(-(share - np.floor(share)) + (sizes == 0) * 2)[:extra]] += 1  # empty groups last
    counts = np.minimum(counts, sizes)  # never more centroids than rows (a tiny group)
    out = []
    for group in np.flatnonzero(counts):
        members = np.ascontiguousarray(rows[assigned == group])
        fine = faiss.Kmeans(rows.shape[1], int(counts[group]), niter=20, seed=seed + int(group),
                            min_points_per_centroid=TRAIN_PER_LIST // 2)  # shares round a little under 39
        fine.train(members)
        out.append(fine.centroids)
    return np.ascontiguousarray(np.concatenate(out), np.float32)


@contextmanager
def files_lock(path: Path, shared: bool) -> Iterator[None]:
    """An advisory ``flock`` on ``<path>.lock``: a save writes the index's three files, and a load
    reads them, as one, so processes sharing a data dir never pair one save's index with
    another's sidecar (the checksums would refuse the pair, and the reader rebuild)."""
    fd = os.open(path.with_name(path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


class VoteIndexCorrupt(RuntimeError):
    """The vote index file or its sidecar cannot be read or does not fit together."""


@dataclass(frozen=True)
class Votes:
    """Best-first photos: ids (m,) int64 image ids, votes (m,) float32 summed LNBNN weights, and
    pairs: image id -> (P, 2) int64 (query descriptor, the photo's keypoint) of every neighbour
    the search found in it, nearer neighbours first (what `core.vote_check` verifies)."""

    ids: np.ndarray
    votes: np.ndarray
    pairs: dict[int, np.ndarray] = field(default_factory=dict)


def neighbour_pairs(labels: np.ndarray, neighbours: int, image_ids: np.ndarray) -> dict[int, np.ndarray]:
    """image id -> (P, 2) (query row, keypoint) of the first `neighbours` columns of `labels`
    (n, ≥K) that fall in each of `image_ids`, column by column (nearest first)."""
    found = np.ascontiguousarray(labels[:, :neighbours].T).ravel()  # column-major: rank 1 of every row first
    rows = np.tile(np.arange(len(labels), dtype=np.int64), neighbours)
    images = np.where(found >= 0, found >> KEYPOINT_BITS, -1)
    keep = np.isin(images, image_ids)
    images, rows, keypoints = images[keep], rows[keep], found[keep] & ((1 << KEYPOINT_BITS) - 1)
    order = np.argsort(images, kind="stable")
    images, rows, keypoints = images[order], rows[order], keypoints[order]
    bounds = np.flatnonzero(np.diff(images)) + 1
    return {int(group[0]): np.stack([r, k], axis=1)
            for group, r, k in zip(np.split(images, bounds), np.split(rows, bounds), np.split(keypoints, bounds))
            if len(group)}


def vote_ids(image_id: int, count: int) -> np.ndarray:
    """(count,) int64 index ids of one photo's descriptors."""
    return (np.int64(image_id) << KEYPOINT_BITS) + np.arange(count, dtype=np.int64)


def _descriptor_ids(image_ids: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(Σ counts,) int64 index ids of the descriptors of photos `image_ids` (m,) with `counts` (m,)."""
    if len(image_ids) == 0:
        return np.zeros(0, np.int64)
    starts = np.repeat(image_ids.astype(np.int64) << KEYPOINT_BITS, counts)
    offsets = np.arange(int(counts.sum()), dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)
    return starts + offsets


def lnbnn_votes(distances: np.ndarray, labels: np.ndarray, neighbours: int) -> tuple[np.ndarray, np.ndarray]:
    """Summed votes per photo from a search of K + 1 neighbours per query descriptor.

    distances (n, K+1) squared L2, labels (n, K+1) index ids (-1: none) -> (image ids (m,),
    votes (m,)), unsorted. A photo counts once per query descriptor, with its nearest descriptor.
    """
    if distances.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.float32)
    root = np.sqrt(np.maximum(distances, 0.0))
    background = root[:, neighbours:neighbours + 1]
    weights = (background - root[:, :neighbours]).ravel()
    found = labels[:, :neighbours].ravel()
    rows = np.repeat(np.arange(len(labels), dtype=np.int64), neighbours)
    keep = (found >= 0) & (labels[:, neighbours:neighbours + 1] >= 0).repeat(neighbours, axis=1).ravel() & (weights > 0)
    images = found[keep] >> KEYPOINT_BITS
    weights, rows = weights[keep], rows[keep]
    _, first = np.unique(rows * (1 << 40) + images, return_index=True)  # row-major: the nearest first
    images, weights = images[first], weights[first]
    ids, inverse = np.unique(images, return_inverse=True)
    return ids.astype(np.int64), np.bincount(inverse, weights=weights).astype(np.float32)


class VoteIndex:
    """The FAISS index of every enrolled descriptor of one model, keyed by photo and keypoint.

    Thread-safe: one lock around every call (a search takes tens of milliseconds).
    """

    def __init__(self, dim: int, path: Path | str | None = None, *, neighbours: int = DEFAULT_NEIGHBOURS,
                 flat_max: int = DEFAULT_FLAT_MAX, pq_m: int = DEFAULT_PQ_M, nprobe: int = DEFAULT_NPROBE,
                 train_vectors: int = TRAIN_VECTORS, train_vectors_max: int = TRAIN_VECTORS_MAX,
                 query_descriptors: int | None = None, hnsw_lists: int = HNSW_LISTS, space: str = "raw") -> None:
        if neighbours < 1:
            raise ValueError(f"neighbours must be >= 1, got {neighbours}")
        if space not in VOTE_SPACES:
            raise ValueError(f"space must be one of {', '.join(VOTE_SPACES)}, got {space!r}")
        self.space = space
        self.dim = int(dim)
        self.path = Path(path) if path is not None else None
        self.neighbours = int(neighbours)
        self.flat_max = int(flat_max)
        self.pq_m = int(pq_m)
        self.nprobe = int(nprobe)
        self.train_vectors = int(train_vectors)  # the least an IVF-PQ rebuild trains on
        self.train_vectors_max = max(int(train_vectors_max), self.train_vectors)  # and the most
        self.query_descriptors = query_descriptors  # a query's strongest that vote (None: all)
        self.hnsw_lists = int(hnsw_lists)  # lists from which the coarse quantizer is HNSW
        self.generation = -1
        self.tag = ""
        self._counts: dict[int, int] = {}
        self._lock = threading.RLock()
        self._index: faiss.Index = self._flat()
        self.kind = "flat"
        self.nlist = 0

    def _flat(self) -> faiss.Index:
        return faiss.IndexIDMap2(faiss.IndexFlatL2(self.dim))

    def mapped(self, descriptors: np.ndarray) -> np.ndarray:
        """Rows (n, d) as stored -> (n, d) float32 C-contiguous in the index's vote space."""
        rows = np.ascontiguousarray(descriptors, np.float32)
        return root_sift(rows) if self.space == "rootsift" and rows.size else rows

    @property
    def ntotal(self) -> int:
        return int(self._index.ntotal)

    def image_ids(self) -> set[int]:
        with self._lock:
            return set(self._counts)

    def held(self, image_ids) -> set[int]:
        """Those of `image_ids` the index holds: in proportion to them, not to the index."""
        with self._lock:
            return {int(i) for i in image_ids if int(i) in self._counts}

    def nlist_for(self, n: int) -> int:
        """IVF lists for n vectors: 4·√n rounded to a power of two (8,192 at 4.1M descriptors,
        about 10⁴ photos; 32,768 at 41M, 10⁵), but no more than its training sample can train
        (`train_vectors_for` / TRAIN_PER_LIST); 0 below flat_max: flat. `needs_rebuild` compares
        with the same cap, so an index a rebuild could not improve is not rebuilt again (uncapped,
        it asked for 32,768 lists from 33.5M descriptors, ≥ 4 × the 5,128 then trainable, and every
        catch-up rebuilt)."""
        if n < self.flat_max:
            return 0
        return min(self._lists_wanted(n), max(1, self.train_vectors_for(n) // TRAIN_PER_LIST))

    @staticmethod
    def _lists_wanted(n: int) -> int:
        return int(2 ** round(math.log2(4 * math.sqrt(max(n, 1)))))

    def train_vectors_for(self, n: int) -> int:
        """Descriptors a rebuild of n trains on: TRAIN_PER_LIST for each list 4·√n asks for,
        within [train_vectors, train_vectors_max] and no more than n. With 200,000 alone the lists
        stopped at 5,128 and grew with the registry: ≈ 8,000 codes a list at 10⁵ photos, so 16
        probes scanned ≈ 129,000 a query descriptor (docs/eval/vote_search_cost.md)."""
        wanted = self._lists_wanted(n) * TRAIN_PER_LIST
        return int(min(max(wanted, self.train_vectors), self.train_vectors_max, n))

    def needs_rebuild(self) -> bool:
        """True when n has outgrown the kind (flat past flat_max) or the lists (n 4× past the
        n they were chosen for)."""
        wanted = self.nlist_for(self.ntotal)
        if self.kind == "flat":
            return wanted > 0
        return wanted >= 4 * self.nlist or wanted == 0

    def reset(self, nlist: int, training: np.ndarray | None = None) -> None:
        """Empty the index as flat (nlist 0) or as IVF-PQ of nlist lists trained on `training` (t, d).
        From HNSW_LISTS lists the coarse quantizer is an HNSW graph of the list centroids, trained
        by FAISS's two-level k-means (√nlist groups, then each split): a flat k-means of 32,768
        lists over 1.3M descriptors would cost ≈ 2 min an iteration of one core (16,384 over 639k took
        33 s), and an exact assignment to them ≈ 250 ms a query (docs/eval/vote_search_cost.md)."""
        with self._lock:
            self._counts = {}
            if nlist <= 0:
                self._index, self.kind, self.nlist = self._flat(), "flat", 0
                return
            rows = self.mapped(training)
            if nlist >= self.hnsw_lists:
                quantizer = faiss.IndexHNSWFlat(self.dim, HNSW_NEIGHBOURS)
                quantizer.hnsw.efSearch = max(HNSW_EF_SEARCH, self.nprobe)
                quantizer.add(two_level_centroids(rows, int(nlist)))
                nlist = quantizer.ntotal  # fewer only where a group holds fewer rows than its share
            else:
                quantizer = faiss.IndexFlatL2(self.dim)
            index = faiss.IndexIVFPQ(quantizer, self.dim, int(nlist), self.pq_m, 8)
            index.train(rows)  # the lists' k-means unless the quantizer holds them; then PQ on residuals
            index.nprobe = min(self.nprobe, int(nlist))
            self._index, self.kind, self.nlist = index, "ivfpq", int(nlist)

    @property
    def quantizer(self) -> str:
        """The coarse quantizer: ``hnsw`` or ``flat`` (also for the flat kind: none)."""
        if self.kind != "ivfpq":
            return "flat"
        return "hnsw" if isinstance(faiss.downcast_index(faiss.extract_index_ivf(self._index).quantizer),
                                    faiss.IndexHNSW) else "flat"

    def add(self, image_id: int, descriptors: np.ndarray) -> None:
        """Add one photo's descriptors (n, d) as stored (replacing any it had)."""
        descriptors = np.ascontiguousarray(descriptors, np.float32)
        if descriptors.ndim != 2 or (len(descriptors) and descriptors.shape[1] != self.dim):
            raise ValueError(f"descriptors must be (n, {self.dim}), got {descriptors.shape}")
        if len(descriptors) >= 1 << KEYPOINT_BITS:
            raise ValueError(f"at most {(1 << KEYPOINT_BITS) - 1} descriptors a photo, got {len(descriptors)}")
        with self._lock:
            if int(image_id) in self._counts:
                self.remove([image_id])
            if len(descriptors):
                self._index.add_with_ids(self.mapped(descriptors), vote_ids(int(image_id), len(descriptors)))
            self._counts[int(image_id)] = len(descriptors)

    def remove(self, image_ids) -> int:
        """Remove photos; returns the descriptors removed."""
        with self._lock:
            present = [int(i) for i in image_ids if int(i) in self._counts]
            if not present:
                return 0
            ids = np.concatenate([vote_ids(i, self._counts[i]) for i in present])
            removed = int(self._index.remove_ids(faiss.IDSelectorBatch(len(ids), faiss.swig_ptr(ids))))
            for i in present:
                del self._counts[i]
            return removed

    def search(self, descriptors: np.ndarray, k: int = 200, allowed_ids: np.ndarray | None = None) -> Votes:
        """The `k` photos with most votes from the query's descriptors (n, d); with `allowed_ids`
        (image ids) the K + 1 neighbours themselves are admissible ones (`selector`), so a photo
        left out takes no neighbour place and no admissible photo's vote is lowered by it. With
        `query_descriptors` only the first that many rows vote: keypoints are stored strongest
        first, so these are the query's strongest (the pairs' rows stay the query's own)."""
        query = self.mapped(descriptors[:self.query_descriptors])
        with self._lock:
            if self.ntotal == 0 or len(query) == 0:
                return Votes(np.zeros(0, np.int64), np.zeros(0, np.float32))
            params = None
            if allowed_ids is not None:
                selector = self.selector(np.asarray(allowed_ids, np.int64))
                if selector is EMPTY:
                    return Votes(np.zeros(0, np.int64), np.zeros(0, np.float32))
                params = self._parameters(selector)
            distances, labels = self._index.search(query, self.neighbours + 1, params=params)
        ids, votes = lnbnn_votes(distances, labels, self.neighbours)
        if len(ids) > k:
            top = np.argpartition(-votes, k - 1)[:k]
            ids, votes = ids[top], votes[top]
        order = np.lexsort((ids, -votes))
        return Votes(ids[order], votes[order], neighbour_pairs(labels, self.neighbours, ids))

    def selector(self, allowed_ids: np.ndarray):
        """The faiss selector of the descriptors of the photos `allowed_ids` (m,) that the index
        holds (caller holds the lock): None when every photo is admissible, EMPTY when none is.
        By cost (`benchmarks/vote_selector.py`, docs/decisions/registry-prefilter.md): up to
        NOT_BATCH_MAX descriptors left out, fewer than admitted (a tree: about a thousand) — ``IDSelectorNot``
        of a batch of theirs (its Bloom filter stays in cache); else a bitmap over descriptor ids
        (512 bytes a photo id, one bit test a vector); a batch of the smaller side where that
        bitmap would pass BITMAP_MAX_BYTES."""
        held = np.fromiter(self._counts, np.int64, len(self._counts))
        admitted = np.isin(held, allowed_ids)
        if admitted.all():
            return None
        if not admitted.any():
            return EMPTY
        counts = np.fromiter(self._counts.values(), np.int64, len(self._counts))
        inside = int(counts[admitted].sum())
        outside = self.ntotal - inside
        width = (1 << KEYPOINT_BITS) // 8
        top = int(held.max()) + 1
        if outside <= min(NOT_BATCH_MAX, inside) or (top * width > BITMAP_MAX_BYTES and outside < inside):
            batch = faiss.IDSelectorBatch(_descriptor_ids(held[~admitted], counts[~admitted]))
            selector = faiss.IDSelectorNot(batch)
            selector.referenced = batch  # the wrapped selector lives as long as the one around it
            return selector
        if top * width > BITMAP_MAX_BYTES:
            return faiss.IDSelectorBatch(_descriptor_ids(held[admitted], counts[admitted]))
        bits = np.zeros((top, width), np.uint8)
        bits[held[admitted]] = 0xFF  # bit (id & 7) of byte id >> 3: a photo's ids fill its row
        bits = bits.ravel()
        selector = faiss.IDSelectorBitmap(top << KEYPOINT_BITS, faiss.swig_ptr(bits))
        selector.referenced = bits
        return selector

    def _parameters(self, selector) -> faiss.SearchParameters | None:
        if selector is None:
            return None
        if self.kind == "ivfpq":
            return faiss.SearchParametersIVF(sel=selector, nprobe=faiss.extract_index_ivf(self._index).nprobe)
        return faiss.SearchParameters(sel=selector)

    # ------------------------------------------------------------------ disk
    def _sidecars(self, path: Path) -> tuple[Path, Path]:
        return path.with_name(path.name + ".json"), path.with_name(path.name + ".photos.npz")

    def save(self, path: Path | str | None = None) -> Path:
        """Index, photo list and sidecar, each written durably; the sidecar (with both checksums) last."""
        target = Path(path) if path is not None else self.path
        if target is None:
            raise ValueError("no path to save the vote index to")
        target.parent.mkdir(parents=True, exist_ok=True)
        sidecar, photos = self._sidecars(target)
        with self._lock:
            data = serialized_index(self._index)
            ids = np.fromiter(self._counts, np.int64, len(self._counts))
            counts = np.fromiter(self._counts.values(), np.int64, len(self._counts))
            buffer = io.BytesIO()
            np.savez(buffer, ids=ids, counts=counts)
            listing = buffer.getvalue()
            meta = {"format": FORMAT, "generation": self.generation, "tag": self.tag, "kind": self.kind,
                    "nlist": self.nlist, "dim": self.dim, "ntotal": self.ntotal, "pq_m": self.pq_m, "space": self.space,
                    "quantizer": self.quantizer, "photos_sha256": hashlib.sha256(listing).hexdigest()}
        meta["sha256"] = hashlib.sha256(data).hexdigest()  # of the snapshot, outside the lock
        with files_lock(target, shared=False):
            write_durable(target, data)
            write_durable(photos, listing)
            write_durable(sidecar, json.dumps(meta).encode())
        self.path = target
        return target

    @classmethod
    def load(cls, path: Path | str, **settings) -> VoteIndex:
        """Read a saved index; FileNotFoundError when absent, VoteIndexCorrupt when damaged."""
        path = Path(path)
        self = cls(1, path, **settings)
        sidecar, photos = self._sidecars(path)
        if not (path.exists() and sidecar.exists() and photos.exists()):
            raise FileNotFoundError(f"no vote index at {path}")
        try:
            with files_lock(path, shared=True):
                meta = json.loads(sidecar.read_text())
                if meta.get("format") != FORMAT:
                    raise VoteIndexCorrupt(f"{sidecar}: unknown format {meta.get('format')!r}")
                listing = photos.read_bytes()
                if hashlib.sha256(listing).hexdigest() != meta.get("photos_sha256"):
                    raise VoteIndexCorrupt(f"{photos}: its bytes do not match the checksum in {sidecar.name}")
                index = read_checked_index(path, meta.get("sha256"))
            arrays = np.load(io.BytesIO(listing))
            counts = dict(zip(arrays["ids"].tolist(), arrays["counts"].tolist()))
        except VoteIndexCorrupt:
            raise
        except ChecksumMismatch:
            raise VoteIndexCorrupt(f"{path}: its bytes do not match the checksums in {sidecar.name}") from None
        except Exception as exc:  # faiss RuntimeError, json / numpy ValueError
            raise VoteIndexCorrupt(f"cannot read vote index {path}: {exc}") from exc
        if index.ntotal != int(meta["ntotal"]) or sum(counts.values()) != index.ntotal:
            raise VoteIndexCorrupt(f"{path}: content does not match its sidecar")
        self.dim, self.generation, self.tag = int(meta["dim"]), int(meta["generation"]), str(meta["tag"])
        self.kind, self.nlist, self.pq_m = str(meta["kind"]), int(meta["nlist"]), int(meta["pq_m"])
        self.space = str(meta.get("space", "raw"))  # a file from before vote spaces holds the rows as stored
        if self.kind == "ivfpq":
            ivf = faiss.extract_index_ivf(index)
            ivf.nprobe = min(self.nprobe, self.nlist)
            quantizer = faiss.downcast_index(ivf.quantizer)
            if isinstance(quantizer, faiss.IndexHNSW):
                quantizer.hnsw.efSearch = max(HNSW_EF_SEARCH, self.nprobe)
        self._index, self._counts = index, counts
        if meta.get("quantizer", "flat") != self.quantizer:
            raise VoteIndexCorrupt(f"{path}: a {self.quantizer} quantizer, its sidecar says {meta.get('quantizer')}")
        return self


# ---------------------------------------------------------------------------------- database


def _rows(store: Store, descriptor_model: str, image_ids: list[int] | None = None) -> list[tuple[int, int]]:
    """(image id, descriptor count) of every signature of the model (that has a BoW)."""
    query = (select(SignatureRecord.image_id, SignatureRecord.descriptor_rows)
             .join(SignatureBow, SignatureBow.signature_id == SignatureRecord.id)
             .where(SignatureRecord.descriptor_model == descriptor_model))
    if image_ids is not None:
        query = query.where(SignatureRecord.image_id.in_(image_ids))
    with store.sessionmaker() as session:
        return [(int(i), int(n)) for i, n in session.execute(query.order_by(SignatureRecord.image_id)).all()]


def database_descriptors(store: Store, descriptor_model: str, image_ids: list[int]) -> dict[int, np.ndarray]:
    """image id -> descriptors (n, d) float32 of the model, for the given photos."""
    query = (select(SignatureRecord.image_id, SignatureRecord.descriptor_rows, SignatureRecord.descriptor_cols,
                    SignatureRecord.descriptor_dtype, SignatureRecord.descriptors)
             .where(SignatureRecord.descriptor_model == descriptor_model, SignatureRecord.image_id.in_(image_ids)))
    with store.sessionmaker() as session:
        return {int(i): decode_descriptors(r, c, t, b) for i, r, c, t, b in session.execute(query).all()}


def _add_from_database(index: VoteIndex, store: Store, descriptor_model: str, image_ids: list[int],
                       progress: Progress | None = None) -> None:
    """Read and add the photos' descriptors READ_CHUNK photos at a time; `progress(done, total)`
    after each chunk (and once before the first)."""
    if progress is not None:
        progress(0, len(image_ids))
    for start in range(0, len(image_ids), READ_CHUNK):
        chunk = image_ids[start:start + READ_CHUNK]
        for image_id, descriptors in database_descriptors(store, descriptor_model, chunk).items():
            index.add(image_id, descriptors)
        if progress is not None:
            progress(min(start + READ_CHUNK, len(image_ids)), len(image_ids))


def rebuild_from_database(index: VoteIndex, store: Store, descriptor_model: str, *, seed: int = 0,
                          progress: Progress | None = None) -> VoteIndex:
    """Empty `index` and fill it with every descriptor of the model, at the database's generation
    (an IVF-PQ index is trained on `index.train_vectors_for(n)` descriptors of photos drawn at
    random); `progress(photos added, photos)` as the adds go (`_add_from_database`)."""
    generation = store.index_generation()
    rows = _rows(store, descriptor_model)
    total = sum(n for _, n in rows)
    nlist = index.nlist_for(total)
    training = None
    if nlist:
        rng = np.random.default_rng(seed)
        per_photo = max(1, total // max(len(rows), 1))
        drawn = rng.choice(len(rows), size=min(len(rows), index.train_vectors_for(total) // per_photo + 1),
                           replace=False)
        sample = database_descriptors(store, descriptor_model, [rows[i][0] for i in drawn])
        training = np.concatenate(list(sample.values())).astype(np.float32)
        nlist = min(nlist, max(1, len(training) // TRAIN_PER_LIST))
    index.reset(nlist, training)
    _add_from_database(index, store, descriptor_model, [i for i, _ in rows], progress)
    index.generation, index.tag = generation, descriptor_model
    return index


def catch_up(index: VoteIndex, store: Store, descriptor_model: str, *, rebuild: bool = True) -> tuple[int, int]:
    """Bring the index to the database by the index change log (`index_changes`), else — where
    the log cannot say — by the difference of photo sets: photos added are read and added, photos
    gone are removed; rebuilt when n outgrows its kind, unless not `rebuild` (the caller builds the
    replacement elsewhere and serves this one meanwhile: `needs_rebuild` stays true). Returns
    (added, removed)."""
    generation = store.index_generation()
    if generation == index.generation and index.tag == descriptor_model:
        return 0, 0
    if index.tag != descriptor_model:
        rebuild_from_database(index, store, descriptor_model)
        return index.ntotal, 0
    changes = changes_since(store, index.generation) if index.generation < generation else None
    if changes is not None and len(changes.added) <= READ_CHUNK * 20:
        generation = changes.generation
        wanted = {i for i, _ in _rows(store, descriptor_model, changes.added)}
        added = sorted(wanted - index.held(wanted))
        gone = sorted(index.held(changes.removed))
    else:
        have = index.image_ids()
        wanted = {i for i, _ in _rows(store, descriptor_model)}
        added, gone = sorted(wanted - have), sorted(have - wanted)
    index.remove(gone)
    _add_from_database(index, store, descriptor_model, added)
    index.generation = generation
    if rebuild and index.needs_rebuild():
        rebuild_from_database(index, store, descriptor_model)
    return len(added), len(gone)
