"""The FAISS index of enrolled images' BoW vectors: the first, cheap stage of identification.

BoW vectors are l2-normalised, so inner product = cosine similarity and ranking by it equals
the thesis's ranking by l2² distance (l2² = 2 − 2·ip). FAISS ids are image ids.

- Small collections (n < ``fast_threshold``): exact search, ``IndexIDMap2(IndexFlatIP)``.
- Larger ones: ``pqfs``, PQ fast-scan with exact refinement (FAISS ``PQ{m}x4fs,RFlat``: m =
  dim / 2 sub-quantisers of 4 bits scanned with SIMD, then the k·k_factor best re-scored exactly
  on the stored float32 vectors), so the similarities returned are exact cosines
  (docs/decisions/bow-index-type.md: 5.2 ms CPU instead of 31.5 ms at 100k, recall@200 1.000).
- ``IndexIVFFlat`` (nlist ≈ √n, nprobe lists) only from ``ivf_threshold``, off by default: on
  the measured collections it lost most of the exact top 200 (docs/decisions/ivf-threshold.md).
  The kind is chosen by n at each (re)build; files of any kind load.

Admissible ids (e.g. trees within a radius) are applied *inside* the search through a faiss
``IDSelectorBatch`` passed in ``SearchParameters``, so the k results are the k best admissible ones.

The index is derived data: the database holds every BoW vector. The file ``<name>.faiss`` is
written atomically (temp file, fsync, os.replace, fsync of the folder) with a JSON sidecar
``<name>.faiss.json`` holding its generation, kind, the kind's parameters and the SHA-256 of the
index bytes (a truncated or bit-flipped file fails that check on load and is rebuilt). The
database's settings table holds the authoritative generation (``index_generation``), bumped in
the same transaction as every change of the enrolled set; `ensure_consistent` rebuilds the
index from the database when the file is missing or unreadable, its generation or id set
differs from the database's, or its kind no longer fits its size.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np
from sqlalchemy import select

from indexer.core.files import write_durable
from indexer.store.blobs import decode_bow
from indexer.store.database import Store
from indexer.store.faiss_files import ChecksumMismatch, read_checked_index, serialized_index
from indexer.store.index_changes import changes_since
from indexer.store.schema import SignatureBow, SignatureRecord

DEFAULT_FAST_THRESHOLD = 20_000  # docs/decisions/bow-index-type.md: PQ fast-scan + exact refinement from here
DEFAULT_PQ_DIMS = 2  # dimensions per 4-bit sub-quantiser: m = 500 for k = 1000 words
DEFAULT_K_FACTOR = 16  # refined candidates per result: 3,200 exact re-scores for the top 200
DEFAULT_IVF_THRESHOLD = 2**62  # IVF only when a caller asks for it (docs/decisions/ivf-threshold.md)
DEFAULT_NPROBE = 16
INDEX_FORMAT = "barkid-bow-index/1"


class IndexCorrupt(RuntimeError):
    """The index file or its sidecar cannot be read or does not fit together."""


@dataclass(frozen=True)
class SearchResult:
    """Best-first BoW candidates: ids (m,) int64 image ids, similarities (m,) float32 cosine."""

    ids: np.ndarray
    similarities: np.ndarray


def l2_normalise(vectors: np.ndarray) -> np.ndarray:
    """(n, k) or (k,) -> float32 rows of unit l2 norm (zero rows stay zero)."""
    v = np.array(vectors, dtype=np.float32, copy=True)
    flat = v.reshape(-1, v.shape[-1])
    norms = np.linalg.norm(flat, axis=1, keepdims=True)
    np.divide(flat, norms, out=flat, where=norms > 0)
    return flat.reshape(v.shape)


class BowIndex:
    """A FAISS inner-product index of BoW vectors keyed by image id, with its generation.

    Thread-safe: every call holds one lock (searches are milliseconds; adds are rare).
    """

    def __init__(self, dim: int, path: Path | str | None = None, *,
                 ivf_threshold: int = DEFAULT_IVF_THRESHOLD, nprobe: int = DEFAULT_NPROBE,
                 fast_threshold: int = DEFAULT_FAST_THRESHOLD, k_factor: int = DEFAULT_K_FACTOR) -> None:
        if dim <= 0:
            raise ValueError(f"index dimension must be positive, got {dim}")
        if k_factor < 1:
            raise ValueError(f"k_factor must be at least 1, got {k_factor}")
        self.dim = int(dim)
        self.path = Path(path) if path is not None else None
        self.ivf_threshold = int(ivf_threshold)
        self.nprobe = int(nprobe)
        self.fast_threshold = int(fast_threshold)
        self.k_factor = int(k_factor)
        self.generation = 0
        self.tag = ""  # what the vectors are: "<descriptor model>|<vocabulary version>"
        self._lock = threading.RLock()
        self._index: faiss.Index = self._flat()
        self._ids: set[int] = set()

    # ------------------------------------------------------------------ construction
    def _flat(self) -> faiss.Index:
        return faiss.IndexIDMap2(faiss.IndexFlatIP(self.dim))

    def _pqfs(self) -> faiss.Index:
        """An untrained ``PQ{m}x4fs,RFlat`` (m = dim / DEFAULT_PQ_DIMS, rounded to a divisor of dim)."""
        index = faiss.index_factory(self.dim, f"PQ{pq_subquantisers(self.dim)}x4fs,RFlat", faiss.METRIC_INNER_PRODUCT)
        faiss.downcast_index(index).k_factor = float(self.k_factor)
        return index

    def kind_for(self, n: int) -> str:
        """The kind a rebuild of n vectors makes: ``ivf`` from ivf_threshold, else ``pqfs`` from
        fast_threshold, else ``flat``."""
        if n >= max(self.ivf_threshold, 1):
            return "ivf"
        if n >= max(self.fast_threshold, 1):
            return "pqfs"
        return "flat"

    @property
    def kind(self) -> str:
        """``flat`` (exact), ``pqfs`` (PQ fast-scan, exact refinement) or ``ivf``."""
        return _kind_of(self._index)

    @property
    def ntotal(self) -> int:
        return int(self._index.ntotal)

    def __len__(self) -> int:
        return self.ntotal

    def parameters(self) -> dict[str, int]:
        """The search parameters of the current kind (written to the sidecar): IVF's nlist and
        nprobe; pqfs's sub-quantisers (pq_m, of pq_nbits bits) and k_factor; none for flat.
        Their recall of the exact top 200: docs/eval/identify_at_scale.md."""
        with self._lock:
            if isinstance(self._index, faiss.IndexIVF):
                return {"nlist": int(self._index.nlist), "nprobe": int(self._index.nprobe)}
            if self.kind == "pqfs":
                refine = faiss.downcast_index(self._index.index)
                base = faiss.downcast_index(refine.base_index)
                return {"pq_m": int(base.pq.M), "pq_nbits": int(base.pq.nbits), "k_factor": int(refine.k_factor)}
            return {}

    def ids(self) -> set[int]:
        """The image ids in the index."""
        with self._lock:
            return set(self._ids)

    def rebuild(self, ids: np.ndarray, vectors: np.ndarray, generation: int | None = None) -> None:
        """Replace the content by `vectors` (n, dim) with `ids` (n,); the kind follows n (`kind_for`).

        pqfs: the sub-quantisers trained on the vectors themselves (FAISS samples 4,096 of them).
        IVF: nlist = round(√n), trained on the vectors themselves.
        """
        ids = np.asarray(ids, dtype=np.int64).ravel()
        vectors = l2_normalise(np.asarray(vectors, dtype=np.float32).reshape(len(ids), -1)) if len(ids) else \
            np.zeros((0, self.dim), np.float32)
        if vectors.shape[1] != self.dim:
            raise ValueError(f"vectors have dimension {vectors.shape[1]}, index has {self.dim}")
        if len(np.unique(ids)) != len(ids):
            raise ValueError("duplicate ids in rebuild")
        n = len(ids)
        kind = self.kind_for(n)
        if kind == "ivf":
            nlist = max(1, int(round(math.sqrt(n))))
            quantizer = faiss.IndexFlatIP(self.dim)
            index: faiss.Index = faiss.IndexIVFFlat(quantizer, self.dim, nlist, faiss.METRIC_INNER_PRODUCT)
            index.train(vectors)
            index.nprobe = min(self.nprobe, nlist)
        elif kind == "pqfs":
            inner = self._pqfs()
            inner.train(vectors)
            index = faiss.IndexIDMap2(inner)
        else:
            index = self._flat()
        if n:
            index.add_with_ids(vectors, ids)
        with self._lock:
            self._index = index
            self._ids = set(int(i) for i in ids)
            if generation is not None:
                self.generation = int(generation)

    def needs_rebuild(self) -> bool:
        """Whether the kind no longer fits the size: flat that reached a larger kind's threshold;
        pqfs at ≥ ivf_threshold or below half fast_threshold; IVF whose lists were trained for a
        size √n is now more than twice away from (or n < ivf_threshold / 2)."""
        n = self.ntotal
        kind = self.kind
        if kind == "flat":
            return self.kind_for(n) != "flat"
        if kind == "pqfs":
            return n >= self.ivf_threshold or n < self.fast_threshold // 2
        nlist = int(self._index.nlist)
        return n < self.ivf_threshold // 2 or not (nlist / 2 <= math.sqrt(max(n, 1)) <= nlist * 2)

    # ------------------------------------------------------------------ changes
    def add(self, ids: np.ndarray | list[int], vectors: np.ndarray) -> None:
        """Add `vectors` (n, dim) under `ids` (n,); an id already present is replaced."""
        ids = np.asarray(ids, dtype=np.int64).ravel()
        vectors = l2_normalise(np.asarray(vectors, dtype=np.float32).reshape(len(ids), -1))
        if vectors.shape[1] != self.dim:
            raise ValueError(f"vectors have dimension {vectors.shape[1]}, index has {self.dim}")
        with self._lock:
            present = [int(i) for i in ids if int(i) in self._ids]
            if present:
                self._remove_present(np.asarray(present, np.int64))
            self._index.add_with_ids(vectors, ids)
            self._ids.update(int(i) for i in ids)

    def _remove_present(self, ids: np.ndarray) -> int:
        """Remove `ids` (m,) from the FAISS index (caller holds the lock). FAISS's refine index
        has no `remove_ids`, but its two parts do, and both compact in order: pqfs removes the
        same positions from the fast-scan codes and the stored vectors, then from the id map.
        The fast-scan codes are packed in blocks of `bbs` = 32 vectors, and with FAISS 1.16.1 an
        add into the last block left partly filled by a removal does not score like a fresh add
        (its stale slots are not cleared), so the kept vectors after the last full block are
        removed too and added back: the last block is then always filled from empty."""
        if self.kind != "pqfs":
            return int(self._index.remove_ids(faiss.IDSelectorBatch(ids)))
        refine = faiss.downcast_index(self._index.index)
        base = faiss.downcast_index(refine.base_index)
        stored_ids = faiss.vector_to_array(self._index.id_map)
        drop = np.isin(stored_ids, ids)
        removed = int(drop.sum())
        if not removed:
            return 0
        kept = np.flatnonzero(~drop)
        tail = kept[len(kept) - len(kept) % int(base.bbs):]
        tail_vectors = refine.refine_index.reconstruct_batch(tail) if len(tail) else None
        gone = drop.copy()
        gone[tail] = True
        positions = faiss.IDSelectorBatch(np.flatnonzero(gone).astype(np.int64))
        counts = {int(faiss.downcast_index(part).remove_ids(positions))
                  for part in (refine.base_index, refine.refine_index)}
        if counts != {int(gone.sum())}:
            raise RuntimeError(f"pqfs removal removed {counts} of {int(gone.sum())} vectors")
        refine.ntotal = refine.refine_index.ntotal
        faiss.copy_array_to_vector(stored_ids[~gone], self._index.id_map)
        self._index.ntotal = refine.ntotal
        self._index.construct_rev_map()
        if len(tail):
            self._index.add_with_ids(tail_vectors, stored_ids[tail])
        return removed

    def remove(self, ids: np.ndarray | list[int]) -> int:
        """Remove `ids`; returns how many were present. Ids the index does not hold are dropped
        first: FAISS's removal scans every vector, and a catch-up asks to remove each photo it
        adds (in case its own writer indexed it), which at 10⁵ photos cost more than the add."""
        with self._lock:
            present = np.array([i for i in map(int, np.asarray(list(ids), dtype=np.int64).ravel())
                                if i in self._ids], np.int64)
            if not len(present):
                return 0
            removed = self._remove_present(present)
            self._ids.difference_update(present.tolist())
            return removed

    # ------------------------------------------------------------------ search
    def search(self, bow: np.ndarray, k: int = 200, allowed_ids: np.ndarray | list[int] | None = None
               ) -> SearchResult:
        """The k enrolled images most similar to `bow` (dim,), best first.

        With `allowed_ids`, only those ids are considered, inside the FAISS search (ID selector),
        so the result has min(k, |allowed ∩ index|) entries (fewer only for IVF lists not probed).
        pqfs: the selector goes to the fast-scan stage (FAISS's refine stage only re-scores what
        that stage found), as a bitmap of the index positions of the allowed ids.
        """
        query = l2_normalise(np.asarray(bow, dtype=np.float32).reshape(1, -1))
        if query.shape[1] != self.dim:
            raise ValueError(f"query has dimension {query.shape[1]}, index has {self.dim}")
        with self._lock:
            n = self.ntotal
            if n == 0 or k <= 0:
                return SearchResult(np.zeros(0, np.int64), np.zeros(0, np.float32))
            params = None
            selector = None
            if allowed_ids is not None:
                allowed = np.asarray(list(allowed_ids) if not isinstance(allowed_ids, np.ndarray)
                                     else allowed_ids, dtype=np.int64).ravel()
                if not len(allowed):
                    return SearchResult(np.zeros(0, np.int64), np.zeros(0, np.float32))
                if self.kind == "pqfs":  # np.isin needs no np.unique (21 ms for 10⁵ ids, 4× the search)
                    return self._search_pqfs_selected(query, int(min(k, n, len(allowed))), allowed)
                allowed = np.unique(allowed)
                n = min(n, len(allowed))
                selector = faiss.IDSelectorBatch(allowed)
            kk = int(min(k, n))
            if self.kind == "ivf":
                params = faiss.SearchParametersIVF(nprobe=self._index.nprobe)
                if selector is not None:
                    params.sel = selector
            elif selector is not None:
                params = faiss.SearchParameters(sel=selector)
            sims, ids = self._index.search(query, kk, params=params)
        keep = ids[0] >= 0
        return SearchResult(ids[0][keep].astype(np.int64), sims[0][keep].astype(np.float32))

    def _search_pqfs_selected(self, query: np.ndarray, k: int, allowed: np.ndarray) -> SearchResult:
        """pqfs search of `query` (1, dim) among the image ids `allowed` (m,) (caller holds the
        lock). The selector is a bitmap over index positions (one bit test per vector; 6.3 ms at
        100k with half of them admissible, against 10 ms for a translated `IDSelectorBatch`)."""
        refine = faiss.downcast_index(self._index.index)
        stored_ids = faiss.vector_to_array(self._index.id_map)
        bits = np.packbits(np.isin(stored_ids, allowed), bitorder="little")
        positions = faiss.IDSelectorBitmap(len(stored_ids), faiss.swig_ptr(bits))
        base_params = faiss.SearchParameters(sel=positions)
        params = faiss.IndexRefineSearchParameters(k_factor=refine.k_factor, base_index_params=base_params)
        sims, labels = refine.search(query, k, params=params)
        keep = labels[0] >= 0
        ids = stored_ids[labels[0][keep]]
        return SearchResult(ids.astype(np.int64), sims[0][keep].astype(np.float32))

    # ------------------------------------------------------------------ disk
    def sidecar_path(self, path: Path | None = None) -> Path:
        path = Path(path or self.path or "")
        return path.with_name(path.name + ".json")

    def save(self, path: Path | str | None = None) -> Path:
        """Write the index and its sidecar atomically (temp file, fsync, os.replace, fsync dir)."""
        target = Path(path) if path is not None else self.path
        if target is None:
            raise ValueError("no path to save the index to")
        target.parent.mkdir(parents=True, exist_ok=True)
        with self._lock:
            data = serialized_index(self._index)
            meta = {"format": INDEX_FORMAT, "generation": self.generation, "kind": self.kind,
                    "tag": self.tag,
                    "dim": self.dim, "ntotal": self.ntotal, "ivf_threshold": self.ivf_threshold,
                    "fast_threshold": self.fast_threshold, **self.parameters()}
        meta["sha256"] = hashlib.sha256(data).hexdigest()  # of the snapshot, outside the lock
        # The sidecar is written last: a crash in between leaves a sidecar whose checksum no
        # longer matches the file, and ensure_consistent then rebuilds.
        write_durable(target, data)
        write_durable(self.sidecar_path(target), json.dumps(meta).encode())
        self.path = target
        return target

    @classmethod
    def load(cls, path: Path | str, *, ivf_threshold: int = DEFAULT_IVF_THRESHOLD,
             nprobe: int = DEFAULT_NPROBE, fast_threshold: int = DEFAULT_FAST_THRESHOLD) -> BowIndex:
        """Read an index saved by `save` (flat, IVF or pqfs, whatever the thresholds now say: a
        kind that no longer fits shows in `needs_rebuild`); pqfs gets back the k_factor of its
        sidecar. Raises FileNotFoundError or IndexCorrupt."""
        path = Path(path)
        sidecar = path.with_name(path.name + ".json")
        if not path.exists() or not sidecar.exists():
            raise FileNotFoundError(f"no BoW index at {path}")
        try:
            meta = json.loads(sidecar.read_text())
            if meta.get("format") != INDEX_FORMAT:
                raise IndexCorrupt(f"{sidecar}: unknown format {meta.get('format')!r}")
            index = read_checked_index(path, meta.get("sha256"))
        except IndexCorrupt:
            raise
        except ChecksumMismatch:
            raise IndexCorrupt(f"{path}: its bytes do not match the checksum in {sidecar.name} "
                               "(truncated or damaged)") from None
        except Exception as exc:  # faiss raises RuntimeError, json ValueError
            raise IndexCorrupt(f"cannot read BoW index {path}: {exc}") from exc
        if index.d != int(meta["dim"]) or index.ntotal != int(meta["ntotal"]):
            raise IndexCorrupt(f"{path}: content does not match its sidecar")
        self = cls(int(meta["dim"]), path, ivf_threshold=ivf_threshold, nprobe=nprobe,
                   fast_threshold=fast_threshold, k_factor=int(meta.get("k_factor", DEFAULT_K_FACTOR)))
        kind = _kind_of(index)
        if kind != meta.get("kind"):
            raise IndexCorrupt(f"{path}: holds a {kind} index, its sidecar says {meta.get('kind')!r}")
        if kind == "ivf":
            index.nprobe = min(nprobe, index.nlist)
            self._ids = set(int(i) for i in _ivf_ids(index))
        else:
            self._ids = set(int(i) for i in faiss.vector_to_array(index.id_map))
        self._index = index
        if kind == "pqfs":
            faiss.downcast_index(index.index).k_factor = float(self.k_factor)
            recorded = {key: meta.get(key) for key in ("pq_m", "pq_nbits")}
            found = {key: value for key, value in self.parameters().items() if key in recorded}
            if recorded != found:
                raise IndexCorrupt(f"{path}: sub-quantisers {found} differ from its sidecar's {recorded}")
        self.generation = int(meta["generation"])
        self.tag = str(meta.get("tag", ""))
        return self


def pq_subquantisers(dim: int, dims_per_subquantiser: int = DEFAULT_PQ_DIMS) -> int:
    """The largest divisor of `dim` that is at most dim / dims_per_subquantiser (PQ's m)."""
    target = max(1, dim // dims_per_subquantiser)
    return max(m for m in range(1, target + 1) if dim % m == 0)


def _kind_of(index: faiss.Index) -> str:
    """``ivf``, ``pqfs`` or ``flat`` for a deserialised index; IndexCorrupt for anything else."""
    if isinstance(index, faiss.IndexIVF):
        return "ivf"
    if isinstance(index, faiss.IndexIDMap2):
        inner = faiss.downcast_index(index.index)
        if isinstance(inner, faiss.IndexFlat):
            return "flat"
        if isinstance(inner, faiss.IndexRefine) and isinstance(faiss.downcast_index(inner.base_index),
                                                               faiss.IndexPQFastScan):
            return "pqfs"
    raise IndexCorrupt(f"unexpected index type {type(index).__name__}")


def _ivf_ids(index: faiss.IndexIVF) -> np.ndarray:
    invlists = index.invlists
    out = []
    for list_no in range(index.nlist):
        size = invlists.list_size(list_no)
        if size:
            out.append(faiss.rev_swig_ptr(invlists.get_ids(list_no), size).copy())
    return np.concatenate(out) if out else np.zeros(0, np.int64)


# ---------------------------------------------------------------------------------- database


def _signature_filter(query, descriptor_model: str | None, vocabulary_version: str | None):
    query = query.join(SignatureBow, SignatureBow.signature_id == SignatureRecord.id)
    if descriptor_model is not None:
        query = query.where(SignatureRecord.descriptor_model == descriptor_model)
    if vocabulary_version is not None:
        query = query.where(SignatureRecord.vocabulary_version == vocabulary_version)
    return query


def index_tag(descriptor_model: str | None, vocabulary_version: str | None) -> str:
    return f"{descriptor_model or '*'}|{vocabulary_version or '*'}"


def database_bows(store: Store, descriptor_model: str | None = None,
                  vocabulary_version: str | None = None,
                  image_ids: list[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """All BoW vectors in the database (of `image_ids` alone when given): ids (n,) int64 image
    ids, vectors (n, k) float32.

    Only signatures of `descriptor_model` and `vocabulary_version` (any when None) with a BoW.
    """
    query = _signature_filter(select(SignatureRecord.image_id, SignatureBow.bow),
                              descriptor_model, vocabulary_version)
    if image_ids is not None:
        query = query.where(SignatureRecord.image_id.in_(image_ids))
    with store.sessionmaker() as session:
        rows = session.execute(query.order_by(SignatureRecord.image_id)).all()
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
    ids = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
    vectors = np.stack([decode_bow(r[1]) for r in rows])
    return ids, vectors


def database_ids(store: Store, descriptor_model: str | None = None,
                 vocabulary_version: str | None = None) -> set[int]:
    """Image ids whose signature of that model / vocabulary has a BoW (what the index must hold)."""
    query = _signature_filter(select(SignatureRecord.image_id), descriptor_model, vocabulary_version)
    with store.sessionmaker() as session:
        return set(session.scalars(query).all())


def rebuild_from_database(store: Store, dim: int, path: Path | str | None = None, *,
                          descriptor_model: str | None = None, vocabulary_version: str | None = None,
                          ivf_threshold: int = DEFAULT_IVF_THRESHOLD, nprobe: int = DEFAULT_NPROBE,
                          fast_threshold: int = DEFAULT_FAST_THRESHOLD, save: bool = True) -> BowIndex:
    """A fresh index of every BoW in the database, at the database's generation; saved to `path`."""
    path = Path(path) if path is not None else store.index_path
    # Read the generation before the vectors: a change committed in between makes the saved
    # generation stale, so the next check rebuilds again rather than trusting a wrong file.
    generation = store.index_generation()
    ids, vectors = database_bows(store, descriptor_model, vocabulary_version)
    index = BowIndex(dim, path, ivf_threshold=ivf_threshold, nprobe=nprobe, fast_threshold=fast_threshold)
    index.tag = index_tag(descriptor_model, vocabulary_version)
    if len(ids) and vectors.shape[1] != dim:
        raise ValueError(f"database BoW vectors have dimension {vectors.shape[1]}, expected {dim}")
    index.rebuild(ids, vectors, generation)
    if save:
        index.save(path)
    return index


READ_CHUNK = 500  # image ids per query when catching up


def catch_up(index: BowIndex, store: Store, *, descriptor_model: str | None = None,
             vocabulary_version: str | None = None) -> int | None:
    """Bring `index` to the database's generation by the change log (`index_changes`): the BoW of
    each photo added is read and added, each photo removed is dropped. Returns the photos changed,
    or None (nothing done) when the log cannot say what changed: then rebuild."""
    changes = changes_since(store, index.generation)
    if changes is None:
        return None
    if changes.removed:
        index.remove(changes.removed)
    added = 0
    for start in range(0, len(changes.added), READ_CHUNK):
        ids, vectors = database_bows(store, descriptor_model, vocabulary_version,
                                     image_ids=changes.added[start:start + READ_CHUNK])
        if len(ids):
            index.remove(ids)  # a photo already indexed (its own writer) is not held twice
            index.add(ids, vectors)
            added += len(ids)
    index.generation = changes.generation
    return added + len(changes.removed)


@dataclass(frozen=True)
class Consistency:
    """What `ensure_consistent` found: ``ok`` or why it rebuilt."""

    rebuilt: bool
    reason: str


def ensure_consistent(store: Store, dim: int, path: Path | str | None = None, *,
                      descriptor_model: str | None = None, vocabulary_version: str | None = None,
                      ivf_threshold: int = DEFAULT_IVF_THRESHOLD, nprobe: int = DEFAULT_NPROBE,
                      fast_threshold: int = DEFAULT_FAST_THRESHOLD) -> tuple[BowIndex, Consistency]:
    """Load the index at `path` (default: beside the database) and check it against the database.

    A file behind the database is caught up by the index change log (and saved). Rebuilds (and
    saves) from the database when the file is missing or corrupt, its dimension differs from
    `dim`, its tag (descriptor model | vocabulary) differs, its generation differs from the
    database's and the log cannot say what changed, its id set differs, or its kind no longer fits its size (a flat file
    of a collection now past fast_threshold becomes pqfs).
    Returns the index to use and what was done.
    """
    path = Path(path) if path is not None else store.index_path
    try:
        index = BowIndex.load(path, ivf_threshold=ivf_threshold, nprobe=nprobe, fast_threshold=fast_threshold)
    except FileNotFoundError:
        reason = "index file missing"
    except IndexCorrupt as exc:
        reason = f"index file unreadable: {exc}"
    else:
        db_generation, file_generation = store.index_generation(), index.generation
        tag = index_tag(descriptor_model, vocabulary_version)
        if index.dim != dim:
            reason = f"index dimension {index.dim} != vocabulary size {dim}"
        elif index.tag != tag:
            reason = f"index holds {index.tag!r}, expected {tag!r}"
        elif index.generation != db_generation and not (
                index.generation < db_generation and index.tag == tag
                and catch_up(index, store, descriptor_model=descriptor_model,
                             vocabulary_version=vocabulary_version) is not None):
            reason = f"index generation {index.generation} != database generation {db_generation}"
        elif index.ids() != database_ids(store, descriptor_model, vocabulary_version):
            reason = "index ids differ from the database"
        elif index.needs_rebuild():
            reason = f"index kind {index.kind} does not fit {index.ntotal} vectors"
        elif index.generation != file_generation:  # caught up: the file takes the change too
            index.save(path)
            return index, Consistency(False, f"caught up from generation {file_generation} by the change log")
        else:
            return index, Consistency(False, "ok")
    index = rebuild_from_database(store, dim, path, descriptor_model=descriptor_model,
                                  vocabulary_version=vocabulary_version, ivf_threshold=ivf_threshold, nprobe=nprobe,
                                  fast_threshold=fast_threshold)
    return index, Consistency(True, reason)
