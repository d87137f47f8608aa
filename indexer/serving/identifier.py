"""Enrollment and identification: the pipeline behind the service.

Identify (``Identifier.identify``): decode → signature (keypoints, descriptors, BoW) → FAISS BoW
search for the top ``candidates`` (200) images, restricted *inside* the search to the images of
trees within ``radius_km`` of (lat, lon) when given (haversine on tree locations; trees without a
location stay admissible) → geometric verification (GV, thesis §2.9: α = 15 neighbours, ρ = 0.33)
of each candidate → per tree, the best GV score over its images → the best tree's score against
the novel-surface threshold. Every stage is timed (milliseconds).

Enrollment protocol (``Identifier.enroll_image``): after a crash an image is either fully
enrolled (database row + signature + index entry) or absent:

1. decode and compute the signature, outside any transaction (nothing written yet);
2. one database transaction inserts the image and its signature, bumps ``index_generation`` and,
   for a bulk job, marks its enrollment item done with the image id; commit (fsync, WAL);
3. the in-memory index gets the vector and the new generation, and is saved atomically
   (temp file, fsync, rename). In a ``batch()`` the save happens once at the end.

The database is the source of truth. A crash after 2 and before 3 leaves a stale index file
whose generation is behind the database: ``ensure_consistent`` (run on start, and whenever a
query sees the database generation move) rebuilds the index from the database, so the committed
image is searchable again. If step 3 fails in the running process (disk full, ...), the image is
deleted again in a compensating transaction and the error is raised; if even that fails, the index
is rebuilt from the database. No path leaves a row that the index silently lacks.
"""

from __future__ import annotations

import json
import logging
import math
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import delete, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from indexer.store.bow_index import (
    DEFAULT_IVF_THRESHOLD,
    BowIndex,
    Consistency,
    ensure_consistent,
)
from indexer.core.matching import batched_geometric_verification
from indexer.core.files import sha256_bytes, write_durable
from indexer.store.blobs import (
    decode_descriptors,
    decode_keypoints,
    encode_bow,
    encode_descriptors,
    encode_keypoints,
)
from indexer.store.database import SETTING_THRESHOLD, SETTING_THRESHOLD_INFO, SETTING_VOCABULARY, Store
from indexer.store.schema import (
    EnrollmentItem,
    IdentificationLog,
    ImageRecord,
    SignatureRecord,
    Surface,
    Tree,
    VocabularyRecord,
)

log = logging.getLogger(__name__)

DEFAULT_CANDIDATES = 200
AUTO_DESCRIPTOR = "deepbark"  # see resolve_backend
DEFAULT_TOP_K = 5
DEFAULT_RADIUS_KM = 5.0
THESIS_GV_ALPHA = 15  # thesis §3.1: α = 15 neighbours, ρ = 0.33, "not adjusted"
THESIS_GV_RHO = 0.33
# The service's GV (session 4): a match needs ⌈ρα⌉ = 2 of its 10 spatial neighbours matched into
# its partner's neighbourhood. Two photos of a surface share only ≈ 1/3 of their keypoints, so the
# thesis's 5 of 15 drops most true matches. Chosen on 10 validation surfaces (the α, ρ probed are
# in docs/eval/session4.md §2; contrast threshold 0.02: best GV mAP for SIFT and DeepBark) and
# confirmed on the 50 test surfaces (600 queries): GV mAP DeepBark 0.874 → 0.931, SIFT 0.847 →
# 0.897 against the thesis's GV (`barkid eval /work/data/aligned --descriptor sift,deepbark
# --scoring gv --max-surfaces 50 --train-split validation --gv-alpha 10 --gv-rho 0.2`).
GV_ALPHA = 10
GV_RHO = 0.2
# Used until `barkid calibrate` stores one: a GV score (α, ρ above) between the best score of a
# photo against 49 other surfaces (≤ 19 for all 600 test queries, SIFT and DeepBark) and against
# its own surface (≥ 59): ⌈√(20 · 59)⌉, the rule of `calibrate.threshold_from_scores`
# (`python benchmarks/impostor_scores.py /work/data/aligned --cache EVAL_CACHE --descriptor sift`).
DEFAULT_THRESHOLD = 35.0
EARTH_RADIUS_KM = 6371.0088


class IdentifyError(ValueError):
    """Bad input to enrollment / identification (the service answers 4xx); nothing was written."""


class NotFound(LookupError):
    """A tree / surface / image id that does not exist (the service answers 404)."""


class UnknownSurface(NotFound):
    """The surface id does not exist."""


class UnknownTree(NotFound):
    """The tree id does not exist."""


class DuplicateImage(ValueError):
    """These exact bytes are already enrolled on this surface; `image_id` is the existing image."""

    def __init__(self, image_id: int, surface_id: int) -> None:
        super().__init__(f"this photo is already enrolled on surface {surface_id} as image {image_id}")
        self.image_id = image_id
        self.surface_id = surface_id


class NotReady(RuntimeError):
    """No vocabulary for the descriptor model yet (run `barkid index vocab` or the demo)."""


# ------------------------------------------------------------------------------------ results


@dataclass
class Candidate:
    """One ranked tree: its best-scoring image and the verified matches with that image.

    matches (M, 4) float32 rows (x_query, y_query, x_image, y_image): pixel coordinates of each
    verified match in the query photo and in the enrolled photo (their own pixel frames);
    pairs (M, 2) int32: the matched keypoints' indices (query signature, enrolled signature).
    score = M, the number of verified matches (the thesis's GV score g).
    """

    rank: int
    tree_id: int
    tree_ref: str
    surface_id: int
    surface_label: str
    image_id: int
    score: int
    bow_similarity: float
    matches: np.ndarray = field(repr=False)
    pairs: np.ndarray | None = field(default=None, repr=False)  # (M, 2) int32 keypoint indices

    def to_dict(self, include_matches: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {
            "rank": self.rank, "tree_id": self.tree_id, "tree_ref": self.tree_ref,
            "surface_id": self.surface_id, "surface_label": self.surface_label,
            "image_id": self.image_id, "score": int(self.score),
            "bow_similarity": round(float(self.bow_similarity), 6),
            "verified_matches": int(len(self.matches)),
        }
        if include_matches:
            pairs = self.pairs if self.pairs is not None else np.full((len(self.matches), 2), -1)
            out["matches"] = [
                {"query": [round(float(r[0]), 2), round(float(r[1]), 2)],
                 "image": [round(float(r[2]), 2), round(float(r[3]), 2)],
                 "query_keypoint": int(p[0]), "image_keypoint": int(p[1])}
                for r, p in zip(self.matches, pairs)
            ]
        return out


@dataclass
class IdentifyResult:
    """The answer to one query.

    novel: the best tree's GV score is below `threshold` (or there is no candidate at all).
    candidates: up to top_k trees, best first. timings_ms: milliseconds per stage
    (decode, signature, geo_filter, bow_search, load, gv, aggregate, total).
    admissible_images: images the geographic filter allowed (None without lat/lon).
    searched: BoW candidates verified. query_keypoints: keypoints found in the query.
    """

    novel: bool
    threshold: float
    threshold_source: str
    candidates: list[Candidate]
    timings_ms: dict[str, float]
    query_keypoints: int
    query_size: tuple[int, int]
    searched: int
    admissible_images: int | None
    descriptor_model: str

    @property
    def best(self) -> Candidate | None:
        return self.candidates[0] if self.candidates else None

    def to_dict(self, include_matches: bool = True) -> dict[str, Any]:
        return {
            "novel": self.novel,
            "threshold": self.threshold,
            "threshold_source": self.threshold_source,
            "descriptor_model": self.descriptor_model,
            "query": {"keypoints": self.query_keypoints, "width": self.query_size[0],
                      "height": self.query_size[1]},
            "searched": self.searched,
            "admissible_images": self.admissible_images,
            "candidates": [c.to_dict(include_matches) for c in self.candidates],
            "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()},
        }


# ------------------------------------------------------------------------------------ helpers


def haversine_km(lat: float, lon: float, lats: np.ndarray, lons: np.ndarray) -> np.ndarray:
    """Great-circle distance in km from (lat, lon) to each of lats (n,), lons (n,) -> (n,)."""
    p1, l1 = math.radians(lat), math.radians(lon)
    p2, l2 = np.radians(np.asarray(lats, np.float64)), np.radians(np.asarray(lons, np.float64))
    a = np.sin((p2 - p1) / 2) ** 2 + math.cos(p1) * np.cos(p2) * np.sin((l2 - l1) / 2) ** 2
    return 2 * EARTH_RADIUS_KM * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def get_or_create_tree(session: Session, external_ref: str, *, species: str | None = None,
                       latitude: float | None = None, longitude: float | None = None,
                       metadata: dict[str, Any] | None = None) -> Tree:
    """The tree with `external_ref`, created with the given fields when absent."""
    tree = session.scalars(select(Tree).where(Tree.external_ref == external_ref)).first()
    if tree is None:
        validate_location(latitude, longitude)
        tree = Tree(external_ref=external_ref, species=species, latitude=latitude,
                    longitude=longitude, metadata_=metadata or {})
        session.add(tree)
        session.flush()
    return tree


def get_or_create_surface(session: Session, tree: Tree, label: str) -> Surface:
    """The surface of `tree` with `label`, created when absent."""
    surface = session.scalars(
        select(Surface).where(Surface.tree_id == tree.id, Surface.label == label)).first()
    if surface is None:
        surface = Surface(tree_id=tree.id, label=label)
        session.add(surface)
        session.flush()
    return surface


def validate_location(latitude: float | None, longitude: float | None) -> None:
    """Raise IdentifyError unless both are None or a valid (lat, lon) in degrees."""
    if (latitude is None) != (longitude is None):
        raise IdentifyError("give both lat and lon, or neither")
    if latitude is not None and longitude is not None:
        if not (-90.0 <= latitude <= 90.0) or not (-180.0 <= longitude <= 180.0) \
                or not (math.isfinite(latitude) and math.isfinite(longitude)):
            raise IdentifyError(f"invalid location lat={latitude}, lon={longitude}")


def vocabulary_setting_key(descriptor_model: str) -> str:
    return f"{SETTING_VOCABULARY}:{descriptor_model}"


def signature_conf_key(descriptor_model: str) -> str:
    return f"signature_conf:{descriptor_model}"


def save_signature_conf(store: Store, descriptor_model: str, conf: Any, session: Session | None = None) -> None:
    """Remember the SignatureConf the enrolled signatures of `descriptor_model` were computed with,
    so that queries use the same one (settings table, JSON)."""
    from dataclasses import asdict

    store.set_setting(signature_conf_key(descriptor_model), json.dumps(asdict(conf), sort_keys=True), session)


def load_signature_conf(store: Store, descriptor_model: str) -> Any | None:
    """The stored SignatureConf of `descriptor_model`, or None."""
    from indexer.core.signatures import SignatureConf

    text = store.get_setting(signature_conf_key(descriptor_model))
    return None if text is None else SignatureConf(**json.loads(text))


def save_vocabulary(store: Store, vocabulary: Any, *, activate: bool = True,
                    path: Path | None = None, signature_conf: Any = None) -> VocabularyRecord:
    """Store `vocabulary` (an `indexer.core.vocabulary.Vocabulary`) in the vocabularies table.

    The blob is the bytes of its `save` file; with `activate` it becomes the active vocabulary of
    its descriptor model, and `signature_conf` (the conf its training signatures used) becomes
    the conf of that model's enrollments and queries. Re-storing the same version replaces the row.
    """
    with tempfile.TemporaryDirectory() as tmp:
        file = Path(tmp) / "vocabulary.npz"
        vocabulary.save(file)
        written = file if file.exists() else next(Path(tmp).iterdir())
        blob = written.read_bytes()
    with store.session() as session:
        row = session.scalars(select(VocabularyRecord).where(
            VocabularyRecord.version == vocabulary.version)).first()
        if row is None:
            row = VocabularyRecord(version=vocabulary.version)
            session.add(row)
        row.descriptor_model = vocabulary.descriptor_model
        row.k = int(vocabulary.centroids.shape[0])
        row.blob = blob
        row.path = str(path) if path is not None else None
        session.flush()
        if activate:
            store.set_setting(vocabulary_setting_key(vocabulary.descriptor_model), vocabulary.version, session)
            if signature_conf is not None:
                save_signature_conf(store, vocabulary.descriptor_model, signature_conf, session)
    return row


def load_vocabulary(store: Store, descriptor_model: str, version: str | None = None) -> Any:
    """The active (or given) vocabulary of `descriptor_model`; raises NotReady when there is none."""
    from indexer.core.vocabulary import Vocabulary

    with store.sessionmaker() as session:
        version = version or store.get_setting(vocabulary_setting_key(descriptor_model), None, session)
        query = select(VocabularyRecord)
        if version is not None:
            query = query.where(VocabularyRecord.version == version)
        else:
            query = query.where(VocabularyRecord.descriptor_model == descriptor_model).order_by(
                VocabularyRecord.id.desc())
        row = session.scalars(query).first()
    if row is None or row.blob is None:
        raise NotReady(f"no vocabulary for descriptor model {descriptor_model!r}; "
                       "run `barkid index vocab TRAIN_DIR` first")
    with tempfile.TemporaryDirectory() as tmp:
        file = Path(tmp) / "vocabulary.npz"
        file.write_bytes(row.blob)
        return Vocabulary.load(file)


def resolve_backend(descriptor: str = "auto", precision: str = "int8", weights_dir: Path | None = None) -> Any:
    """A descriptor backend by name. ``auto`` = the descriptor the evaluation ranks first for
    serving, `AUTO_DESCRIPTOR`: DeepBark (int8) since session 3 — on 50 held-out synthetic test
    surfaces it beats SIFT with every scoring (GV mAP 0.792 against 0.761, LR 0.897 against
    0.880; models/weights/MODEL_CARD.md). Name ``sift`` (BARKID_DESCRIPTOR) to serve SIFT."""
    from indexer.core.signatures import make_backend

    return make_backend(AUTO_DESCRIPTOR if descriptor == "auto" else descriptor, precision, weights_dir)


def open_identifier(store: Store, descriptor: str = "auto", precision: str = "int8",
                    weights_dir: Path | None = None, **kwargs: Any) -> Identifier:
    """`Identifier.open` with the backend of `resolve_backend` (kwargs go to `Identifier.open`)."""
    backend = resolve_backend(descriptor, precision, weights_dir)
    return Identifier.open(store, backend=backend, **kwargs)


def register_model(store: Store, backend: Any) -> None:
    """Record the backend's descriptor model in the models table (once per name/precision/hash).

    Learned models (`OnnxBackend`): the ONNX file's sha256, precision and path; hand-crafted ones:
    precision "none" and the model id's version part in place of a hash."""
    from indexer.store.schema import ModelRecord

    descriptor = getattr(backend, "_descriptor", None)
    sha = getattr(descriptor, "sha256", None) or str(backend.model_id).split(":", 1)[-1]
    precision = getattr(descriptor, "precision", None) or "none"
    path = getattr(descriptor, "path", None)
    with store.session() as session:
        exists = session.scalars(select(ModelRecord.id).where(
            ModelRecord.name == backend.name, ModelRecord.precision == str(precision),
            ModelRecord.sha256 == str(sha)[:64])).first()
        if exists is None:
            session.add(ModelRecord(name=backend.name, precision=str(precision), sha256=str(sha)[:64],
                                    path=str(path) if path is not None else None))


# ------------------------------------------------------------------------------------ photos on disk

IMAGES_DIR = "images"


def _extension(data: bytes) -> str:
    if data[:3] == b"\xff\xd8\xff":
        return ".jpg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return ".png"
    if data[:2] == b"BM":
        return ".bmp"
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return ".tif"
    if data[:4] == b"RIFF":
        return ".webp"
    return ".img"


def _write_photo(path: Path, data: bytes) -> None:
    """Store a content-addressed photo durably; skipped when it is already there."""
    if path.exists() and path.stat().st_size == len(data):
        return
    write_durable(path, data)


# ------------------------------------------------------------------------------------ candidates


@dataclass
class _DatabaseSignature:
    """What GV needs of one enrolled image (decoded from its signature row)."""

    image_id: int
    surface_id: int
    surface_label: str
    tree_id: int
    tree_ref: str
    keypoints: np.ndarray  # (n, 4) float32
    descriptors: np.ndarray  # (n, D) as stored (uint8 / float16 / float32)
    neighbours: np.ndarray | None  # (n, a) int32, a = min(alpha, n - 1), or None


# ------------------------------------------------------------------------------------ identifier


class Identifier:
    """Enrolls photos and identifies query photos against one database + BoW index.

    Thread-safe: writes (enrollment, deletion, index refresh) are serialised by a lock;
    identifications run concurrently with each other and only take that lock when the database
    generation moved (another process enrolled) and the index must be refreshed.
    """

    def __init__(self, store: Store, backend: Any, signature_conf: Any, vocabulary: Any,
                 index: BowIndex, *, candidates: int = DEFAULT_CANDIDATES,
                 threshold: float | None = None, radius_km: float = DEFAULT_RADIUS_KM,
                 gv_alpha: int = GV_ALPHA, gv_rho: float = GV_RHO,
                 ivf_threshold: int = DEFAULT_IVF_THRESHOLD, blas_threads: int | None = 1) -> None:
        if vocabulary.descriptor_model != backend.model_id:
            raise ValueError(f"vocabulary {vocabulary.version} is for {vocabulary.descriptor_model!r}, "
                             f"not for the backend's {backend.model_id!r}")
        if candidates < 1:
            raise ValueError(f"candidates must be >= 1, got {candidates}")
        self.store = store
        self.backend = backend
        self.signature_conf = signature_conf
        self.vocabulary = vocabulary
        self.index = index
        self.candidates = int(candidates)
        self.threshold_override = threshold
        self.radius_km = float(radius_km)
        self.gv_alpha = int(gv_alpha)
        self.gv_rho = float(gv_rho)
        self.ivf_threshold = int(ivf_threshold)
        self.blas_threads = blas_threads
        self._blas_controller: Any = None
        self.last_consistency: Consistency | None = None
        self._write_lock = threading.RLock()
        self._batch_depth = 0
        self._dirty = False
        self._warned_calibration = False

    @property
    def descriptor_model(self) -> str:
        return str(self.backend.model_id)

    def _blas_limit(self) -> Any:
        """Context that caps BLAS threads at `blas_threads` while a query runs (threadpoolctl).

        GV's GEMMs are many medium ones; on this 2-core machine, shared, two OpenBLAS threads
        made them 2.7× slower than one (200 candidates: 418 ms vs 152 ms wall). None, or
        threadpoolctl missing: BLAS is left as configured (OPENBLAS_NUM_THREADS)."""
        from contextlib import nullcontext

        if self.blas_threads is None:
            return nullcontext()
        if self._blas_controller is None:
            try:
                from threadpoolctl import ThreadpoolController
            except ImportError:
                self.blas_threads = None
                return nullcontext()
            self._blas_controller = ThreadpoolController()
        return self._blas_controller.limit(limits=int(self.blas_threads), user_api="blas")

    @property
    def vocabulary_version(self) -> str:
        return str(self.vocabulary.version)

    @classmethod
    def open(cls, store: Store, *, descriptor: str = "sift", precision: str = "int8",
             weights_dir: Path | None = None, index_path: Path | None = None,
             candidates: int = DEFAULT_CANDIDATES, threshold: float | None = None,
             radius_km: float = DEFAULT_RADIUS_KM, ivf_threshold: int = DEFAULT_IVF_THRESHOLD,
             backend: Any = None, signature_conf: Any = None, gv_alpha: int = GV_ALPHA,
             gv_rho: float = GV_RHO, faiss_threads: int | None = 1,
             blas_threads: int | None = 1) -> Identifier:
        """The identifier of a service: backend, signature conf, active vocabulary, consistent index.

        The signature conf is, in order: `signature_conf`, the one stored with the active
        vocabulary (`save_vocabulary(signature_conf=...)`), the backend's preset.

        Raises NotReady when the database has no vocabulary for the backend's model, and
        `signatures.BackendUnavailable` when a learned model's weights are missing.
        Runs `ensure_consistent` (the index is rebuilt from the database when needed); what it
        found is in `last_consistency`. `faiss_threads` sets FAISS's OpenMP threads for the
        process (None: leave them): a one-query search gains nothing from them and, on a shared
        CPU, loses a lot (10k BoW search measured 72 ms with 2 threads vs 11 ms with 1 under load).
        """
        if faiss_threads is not None:
            import faiss

            faiss.omp_set_num_threads(int(faiss_threads))
        from indexer.core.signatures import SIGNATURE_PRESETS, make_backend, patch_mismatches

        backend = backend if backend is not None else make_backend(descriptor, precision, weights_dir)
        conf = signature_conf if signature_conf is not None else load_signature_conf(store, backend.model_id)
        if conf is None:
            conf = SIGNATURE_PRESETS[backend.name]
        for mismatch in patch_mismatches(conf, backend):
            log.warning("%s: signature settings differ from the model's training: %s", backend.model_id, mismatch)
        vocabulary = load_vocabulary(store, backend.model_id)
        register_model(store, backend)
        path = Path(index_path) if index_path is not None else store.index_path
        index, consistency = ensure_consistent(
            store, vocabulary.k, path, descriptor_model=backend.model_id,
            vocabulary_version=vocabulary.version, ivf_threshold=ivf_threshold)
        identifier = cls(store, backend, conf, vocabulary, index, candidates=candidates,
                         threshold=threshold, radius_km=radius_km, ivf_threshold=ivf_threshold,
                         gv_alpha=gv_alpha, gv_rho=gv_rho, blas_threads=blas_threads)
        identifier.last_consistency = consistency
        return identifier

    # ---------------------------------------------------------------- thresholds
    def calibration_applies(self, info: dict | None = None) -> bool:
        """Whether the stored calibration (`info`, default: read from the settings table) was made
        with this identifier's GV α, ρ and descriptor model. A calibration that predates the record
        of one of them counts as made with the thesis's α = 15, ρ = 0.33 (the only GV of those
        versions) and with any model."""
        if info is None:
            info = self.store.get_json_setting(SETTING_THRESHOLD_INFO) or {}
        alpha, rho, model = info.get("gv_alpha"), info.get("gv_rho"), info.get("descriptor_model")
        return (int(THESIS_GV_ALPHA if alpha is None else alpha) == self.gv_alpha
                and math.isclose(float(THESIS_GV_RHO if rho is None else rho), self.gv_rho)
                and (model is None or model == self.descriptor_model))

    def current_threshold(self) -> tuple[float, str]:
        """(threshold, source): the constructor override ("setting"), else the calibrated one
        ("calibrated", from the settings table), else DEFAULT_THRESHOLD ("default").

        A GV score counts different things under other GV settings or another descriptor model,
        so a calibration made for others is not used (`calibration_applies`)."""
        if self.threshold_override is not None:
            return float(self.threshold_override), "setting"
        stored = self.store.get_setting(SETTING_THRESHOLD)
        info = (self.store.get_json_setting(SETTING_THRESHOLD_INFO) or {}) if stored is not None else {}
        if stored is not None and not self.calibration_applies(info):
            if not self._warned_calibration:
                log.warning("the stored threshold was calibrated for other GV settings or another model "
                            "(%s); using the default %g until `barkid calibrate` runs again",
                            info, DEFAULT_THRESHOLD)
                self._warned_calibration = True
            stored = None
        if stored is not None:
            try:
                return float(json.loads(stored)), "calibrated"
            except (ValueError, TypeError):
                pass
        return DEFAULT_THRESHOLD, "default"

    # ---------------------------------------------------------------- index upkeep
    def ensure_consistent(self) -> Consistency:
        """Check the index against the database; rebuild it from the database when they differ."""
        with self._write_lock:
            if self._dirty:
                self.flush()
            index, consistency = ensure_consistent(
                self.store, self.vocabulary.k, self.index.path or self.store.index_path,
                descriptor_model=self.descriptor_model, vocabulary_version=self.vocabulary_version,
                ivf_threshold=self.ivf_threshold, nprobe=self.index.nprobe)
            self.index = index
            self.last_consistency = consistency
            return consistency

    def rebuild_index(self) -> None:
        """Rebuild the index from the database now (and save it)."""
        from indexer.store.bow_index import rebuild_from_database

        with self._write_lock:
            self.index = rebuild_from_database(
                self.store, self.vocabulary.k, self.index.path or self.store.index_path,
                descriptor_model=self.descriptor_model, vocabulary_version=self.vocabulary_version,
                ivf_threshold=self.ivf_threshold, nprobe=self.index.nprobe)
            self._dirty = False

    def _refresh_if_stale(self) -> None:
        """Another process changed the enrolled set: bring the index up to the database."""
        if self.store.index_generation() == self.index.generation:
            return
        with self._write_lock:
            if self.store.index_generation() != self.index.generation:
                self.ensure_consistent()

    @contextmanager
    def batch(self) -> Iterator[None]:
        """Defer index saves to the end of the block (bulk enrollment); the database still commits
        every image on its own, so a crash inside the block loses nothing acknowledged (the
        index is rebuilt from the database on the next start)."""
        with self._write_lock:
            self._batch_depth += 1
        try:
            yield
        finally:
            with self._write_lock:
                self._batch_depth -= 1
                if self._batch_depth == 0:
                    self.flush()

    def flush(self) -> None:
        """Save the index if it has unsaved changes (rebuilding it when its kind no longer fits)."""
        with self._write_lock:
            if self._dirty:
                if self.index.needs_rebuild():
                    self.rebuild_index()
                else:
                    self.index.save(self.index.path or self.store.index_path)
                self._dirty = False

    def _index_changed(self) -> None:
        if self._batch_depth:
            self._dirty = True
            return
        if self.index.needs_rebuild():
            self.rebuild_index()  # flat grew past the IVF threshold, or IVF lists no longer fit n
        else:
            self.index.save(self.index.path or self.store.index_path)
        self._dirty = False

    def _apply_to_index(self, previous: int, generation: int, change: Any) -> None:
        """After a committed change that moved the database generation previous -> generation:
        apply `change` to the in-memory index. If the database was at another generation than
        the index (another process changed the enrolled set meanwhile), re-check the whole index
        against the database instead, so its changes are not hidden behind a matching number."""
        in_step = previous == self.index.generation
        change()
        self.index.generation = generation
        if in_step:
            self._index_changed()
        else:
            self._dirty = False
            self.ensure_consistent()

    # ---------------------------------------------------------------- enrollment
    def signature_of(self, image: np.ndarray, mask: np.ndarray | None = None) -> Any:
        """The signature (with BoW) of a decoded photo (H, W, 3) uint8 BGR; mask (H, W) or None."""
        from indexer.core.signatures import compute_signature

        return compute_signature(image, mask, self.backend, self.signature_conf, self.vocabulary)

    def _neighbours(self, keypoints: np.ndarray) -> np.ndarray:
        from indexer.core.matching import spatial_neighbours

        return spatial_neighbours(keypoints, self.gv_alpha)

    def enroll_image(self, surface_id: int, image_bytes: bytes, name: str = "upload", *,
                     image: np.ndarray | None = None, mask: np.ndarray | None = None,
                     enrollment_item_id: int | None = None) -> int:
        """Enroll one photo on an existing surface; returns the new image id.

        `image` (H, W, 3) uint8 BGR when the caller already decoded `image_bytes`; `mask` (H, W)
        uint8 255 = bark. With `enrollment_item_id`, that item is marked done with the image id
        in the same transaction. Raises ImageError (bad bytes), UnknownSurface, DuplicateImage;
        on any error nothing is left in the database or the index.
        """
        from indexer.core.imageio import decode_image
        from indexer.store.blobs import encode_neighbours

        if not isinstance(image_bytes, (bytes, bytearray, memoryview)):
            raise IdentifyError("image_bytes must be bytes")
        image_bytes = bytes(image_bytes)
        if image is None:
            image = decode_image(image_bytes, name=name)
        digest = sha256_bytes(image_bytes)
        with self.store.sessionmaker() as session:  # fail fast, before the costly signature
            self._check_surface(session, surface_id, digest)
        signature = self.signature_of(image, mask)
        neighbours = self._neighbours(signature.keypoints)
        rows, cols, dtype, blob = encode_descriptors(signature.descriptors)
        relative = Path(IMAGES_DIR) / digest[:2] / (digest + _extension(image_bytes))
        _write_photo(self.store.data_dir / relative, image_bytes)
        mask_relative = None
        if mask is not None:
            import cv2

            ok, png = cv2.imencode(".png", np.asarray(mask, np.uint8))
            if ok:
                mask_relative = Path(IMAGES_DIR) / digest[:2] / (digest + "_mask.png")
                _write_photo(self.store.data_dir / mask_relative, png.tobytes())
        with self._write_lock:
            try:
                with self.store.session() as session:
                    self._check_surface(session, surface_id, digest)
                    record = ImageRecord(surface_id=surface_id, sha256=digest, file_name=name[:500],
                                         path=relative.as_posix(),
                                         mask_path=mask_relative.as_posix() if mask_relative else None,
                                         width=int(image.shape[1]), height=int(image.shape[0]),
                                         bytes=len(image_bytes))
                    session.add(record)
                    session.flush()
                    session.add(SignatureRecord(
                        image_id=record.id, descriptor_model=self.descriptor_model,
                        vocabulary_version=self.vocabulary_version, n=len(signature.keypoints),
                        keypoints=encode_keypoints(signature.keypoints), descriptor_rows=rows,
                        descriptor_cols=cols, descriptor_dtype=dtype, descriptors=blob,
                        bow=encode_bow(signature.bow), neighbours_alpha=self.gv_alpha,
                        neighbours=encode_neighbours(neighbours)))
                    if enrollment_item_id is not None:
                        item = session.get(EnrollmentItem, enrollment_item_id)
                        if item is None:
                            raise IdentifyError(f"no enrollment item {enrollment_item_id}")
                        item.status = "done"
                        item.error = None
                        item.image_id = record.id
                        item.surface_id = surface_id
                    previous = self.store.index_generation(session)
                    generation = self.store.bump_index_generation(session)
                    image_id = int(record.id)
            except IntegrityError as error:
                with self.store.sessionmaker() as session:
                    self._check_surface(session, surface_id, digest)
                raise IdentifyError(f"could not enroll {name}: {error.orig}") from error
            # Committed. Now the index; on failure undo the database (or rebuild the index).
            try:
                self._apply_to_index(previous, generation,
                                     lambda: self.index.add([image_id], signature.bow[None, :]))
            except BaseException:
                self._undo_enrollment(image_id)
                raise
        return image_id

    def _check_surface(self, session: Session, surface_id: int, digest: str) -> None:
        if session.get(Surface, surface_id) is None:
            raise UnknownSurface(f"no surface {surface_id}")
        existing = session.scalars(select(ImageRecord.id).where(
            ImageRecord.surface_id == surface_id, ImageRecord.sha256 == digest)).first()
        if existing is not None:
            raise DuplicateImage(int(existing), surface_id)

    def _undo_enrollment(self, image_id: int) -> None:
        """The index write failed after the commit: delete the image again, else rebuild."""
        try:
            self.index.remove([image_id])
            with self.store.session() as session:
                session.execute(delete(ImageRecord).where(ImageRecord.id == image_id))
                self.index.generation = self.store.bump_index_generation(session)
            self.index.save(self.index.path or self.store.index_path)
        except Exception:
            try:
                self.rebuild_index()
            except Exception:
                pass  # the next ensure_consistent (generation mismatch) rebuilds

    def _delete_where(self, image_ids_query: Any, delete_statement: Any) -> int:
        """Run `delete_statement` (cascading to images) and drop the images from the index;
        -1 when it deleted nothing (nothing is changed then)."""
        with self._write_lock:
            with self.store.session() as session:
                ids = [int(i) for i in session.scalars(image_ids_query).all()]
                if session.execute(delete_statement).rowcount == 0:
                    session.rollback()
                    return -1
                previous = self.store.index_generation(session)
                generation = self.store.bump_index_generation(session)
            self._apply_to_index(previous, generation, lambda: self.index.remove(ids))
            return len(ids)

    def delete_images(self, image_ids: Iterable[int]) -> int:
        """Delete images (rows, signatures) and their index entries; returns how many existed."""
        ids = [int(i) for i in image_ids]
        if not ids:
            return 0
        removed = self._delete_where(select(ImageRecord.id).where(ImageRecord.id.in_(ids)),
                                     delete(ImageRecord).where(ImageRecord.id.in_(ids)))
        return max(removed, 0)

    def delete_surface(self, surface_id: int) -> int:
        """Delete a surface with its images; returns the number of images removed.
        Raises UnknownSurface when it does not exist."""
        removed = self._delete_where(select(ImageRecord.id).where(ImageRecord.surface_id == surface_id),
                                     delete(Surface).where(Surface.id == surface_id))
        if removed < 0:
            raise UnknownSurface(f"no surface {surface_id}")
        return removed

    def delete_tree(self, tree_id: int) -> int:
        """Delete a tree with its surfaces and images; returns the number of images removed.
        Raises UnknownTree when it does not exist."""
        removed = self._delete_where(
            select(ImageRecord.id).join(Surface).where(Surface.tree_id == tree_id),
            delete(Tree).where(Tree.id == tree_id))
        if removed < 0:
            raise UnknownTree(f"no tree {tree_id}")
        return removed

    def reindex(self, *, progress: bool = True) -> dict[str, int]:
        """Recompute every image's signature for the current backend and vocabulary.

        Same descriptor model: only the BoW is recomputed from the stored descriptors (fast).
        Another model: the stored photo (and mask) is read again and the signature recomputed;
        images whose photo is missing are counted as ``missing`` and keep their old signature.
        Returns counts {"bow": ..., "recomputed": ..., "missing": ..., "current": ...}.
        """
        from tqdm import tqdm

        from indexer.core.imageio import read_image, read_mask
        from indexer.store.blobs import encode_neighbours

        counts = {"current": 0, "bow": 0, "recomputed": 0, "missing": 0}
        with self.store.sessionmaker() as session:
            image_ids = [int(i) for i in session.scalars(select(ImageRecord.id).order_by(ImageRecord.id))]
        with self._write_lock:
            for image_id in tqdm(image_ids, desc="reindex", unit="photo", disable=not progress):
                with self.store.session() as session:
                    record = session.get(ImageRecord, image_id)
                    if record is None:
                        continue
                    rows = {s.descriptor_model: s for s in record.signatures}
                    current = rows.get(self.descriptor_model)
                    if current is not None and current.vocabulary_version == self.vocabulary_version \
                            and current.neighbours_alpha == self.gv_alpha and current.bow is not None:
                        counts["current"] += 1
                        continue
                    if current is not None:
                        descriptors = decode_descriptors(current.descriptor_rows, current.descriptor_cols,
                                                         current.descriptor_dtype, current.descriptors)
                        keypoints = decode_keypoints(current.keypoints, current.n)
                        current.bow = encode_bow(self.vocabulary.bow(descriptors, self.descriptor_model))
                        current.vocabulary_version = self.vocabulary_version
                        current.neighbours = encode_neighbours(self._neighbours(keypoints))
                        current.neighbours_alpha = self.gv_alpha
                        counts["bow"] += 1
                        continue
                    photo = self.store.data_dir / record.path if record.path else None
                    if photo is None or not photo.exists():
                        counts["missing"] += 1
                        continue
                    mask = read_mask(self.store.data_dir / record.mask_path) if record.mask_path else None
                    signature = self.signature_of(read_image(photo), mask)
                    rows_, cols, dtype, blob = encode_descriptors(signature.descriptors)
                    for old in record.signatures:
                        session.delete(old)
                    session.flush()
                    session.add(SignatureRecord(
                        image_id=image_id, descriptor_model=self.descriptor_model,
                        vocabulary_version=self.vocabulary_version, n=len(signature.keypoints),
                        keypoints=encode_keypoints(signature.keypoints), descriptor_rows=rows_,
                        descriptor_cols=cols, descriptor_dtype=dtype, descriptors=blob,
                        bow=encode_bow(signature.bow), neighbours_alpha=self.gv_alpha,
                        neighbours=encode_neighbours(self._neighbours(signature.keypoints))))
                    counts["recomputed"] += 1
            with self.store.session() as session:
                self.store.bump_index_generation(session)
            self.rebuild_index()
        return counts

    # ---------------------------------------------------------------- identification
    def admissible_image_ids(self, lat: float, lon: float, radius_km: float) -> np.ndarray:
        """Ids (n,) int64 of indexed images whose tree is within radius_km of (lat, lon) or has
        no location. A bounding box in SQL (portable), then the exact haversine in numpy."""
        dlat = math.degrees(radius_km / EARTH_RADIUS_KM)
        coslat = max(math.cos(math.radians(lat)), 1e-6)
        dlon = min(180.0, math.degrees(radius_km / (EARTH_RADIUS_KM * coslat)))
        lat_lo, lat_hi = lat - dlat, lat + dlat
        query = (select(ImageRecord.id, Tree.latitude, Tree.longitude)
                 .join(Surface, ImageRecord.surface_id == Surface.id)
                 .join(Tree, Surface.tree_id == Tree.id)
                 .join(SignatureRecord, SignatureRecord.image_id == ImageRecord.id)
                 .where(SignatureRecord.descriptor_model == self.descriptor_model,
                        SignatureRecord.vocabulary_version == self.vocabulary_version))
        near = Tree.latitude.between(lat_lo, lat_hi)
        if dlon < 180.0 and lat_hi < 90.0 and lat_lo > -90.0:
            lon_lo, lon_hi = lon - dlon, lon + dlon
            if lon_lo < -180.0:
                lon_box = (Tree.longitude >= lon_lo + 360.0) | (Tree.longitude <= lon_hi)
            elif lon_hi > 180.0:
                lon_box = (Tree.longitude >= lon_lo) | (Tree.longitude <= lon_hi - 360.0)
            else:
                lon_box = Tree.longitude.between(lon_lo, lon_hi)
            near = near & lon_box
        query = query.where(Tree.latitude.is_(None) | Tree.longitude.is_(None) | near)
        with self.store.sessionmaker() as session:
            rows = session.execute(query).all()
        if not rows:
            return np.zeros(0, np.int64)
        ids = np.fromiter((r[0] for r in rows), np.int64, len(rows))
        lats = np.array([np.nan if r[1] is None else r[1] for r in rows], np.float64)
        lons = np.array([np.nan if r[2] is None else r[2] for r in rows], np.float64)
        located = ~(np.isnan(lats) | np.isnan(lons))
        keep = ~located
        if located.any():
            keep[located] = haversine_km(lat, lon, lats[located], lons[located]) <= radius_km
        return ids[keep]

    def _load_candidates(self, image_ids: np.ndarray) -> dict[int, _DatabaseSignature]:
        from indexer.store.blobs import decode_neighbours

        if not len(image_ids):
            return {}
        query = (select(SignatureRecord.image_id, SignatureRecord.n, SignatureRecord.keypoints,
                        SignatureRecord.descriptor_rows, SignatureRecord.descriptor_cols,
                        SignatureRecord.descriptor_dtype, SignatureRecord.descriptors,
                        SignatureRecord.neighbours_alpha, SignatureRecord.neighbours,
                        ImageRecord.surface_id, Surface.label, Surface.tree_id, Tree.external_ref)
                 .join(ImageRecord, SignatureRecord.image_id == ImageRecord.id)
                 .join(Surface, ImageRecord.surface_id == Surface.id)
                 .join(Tree, Surface.tree_id == Tree.id)
                 .where(SignatureRecord.descriptor_model == self.descriptor_model,
                        SignatureRecord.image_id.in_([int(i) for i in image_ids])))
        with self.store.sessionmaker() as session:
            rows = session.execute(query).all()
        out: dict[int, _DatabaseSignature] = {}
        for r in rows:
            neighbours = None
            if r.neighbours is not None and r.neighbours_alpha == self.gv_alpha:
                neighbours = decode_neighbours(r.neighbours, r.n)
            out[int(r.image_id)] = _DatabaseSignature(
                int(r.image_id), int(r.surface_id), r.label, int(r.tree_id), r.external_ref,
                decode_keypoints(r.keypoints, r.n),
                # stored dtype (uint8 / float16): cast to float32 once, inside the GEMM's buffer
                decode_descriptors(r.descriptor_rows, r.descriptor_cols, r.descriptor_dtype, r.descriptors,
                                   as_stored=True),
                neighbours)
        return out

    def identify(self, image_bytes: bytes | None, *, top_k: int = DEFAULT_TOP_K,
                 lat: float | None = None, lon: float | None = None,
                 radius_km: float | None = None, image: np.ndarray | None = None,
                 mask: np.ndarray | None = None, key_id: int | None = None, log: bool = True,
                 name: str = "upload") -> IdentifyResult:
        """Identify one photo (see the module docstring for the stages).

        lat/lon in degrees: only trees within `radius_km` (default: the identifier's) or without a
        location are searched. With `log`, the query is written to the identification log with
        `key_id`. `image` (H, W, 3) uint8 BGR skips decoding. Raises ImageError for bad bytes,
        IdentifyError for bad arguments. BLAS threads are capped at `blas_threads` meanwhile.
        """
        with self._blas_limit():
            return self._identify(image_bytes, top_k=top_k, lat=lat, lon=lon, radius_km=radius_km,
                                  image=image, mask=mask, key_id=key_id, log=log, name=name)

    def _identify(self, image_bytes: bytes | None, *, top_k: int, lat: float | None, lon: float | None,
                  radius_km: float | None, image: np.ndarray | None, mask: np.ndarray | None,
                  key_id: int | None, log: bool, name: str) -> IdentifyResult:
        from indexer.core.imageio import decode_image
        from indexer.core.matching import spatial_neighbours

        if isinstance(top_k, bool) or int(top_k) != top_k or top_k < 1:
            raise IdentifyError(f"top_k must be a positive integer, got {top_k!r}")
        validate_location(lat, lon)
        radius = self.radius_km if radius_km is None else float(radius_km)
        if not (radius > 0 and math.isfinite(radius)):
            raise IdentifyError(f"radius_km must be a positive number, got {radius_km!r}")
        timings: dict[str, float] = {}
        t0 = tick = time.perf_counter()

        def lap(stage: str) -> None:
            nonlocal tick
            now = time.perf_counter()
            timings[stage] = (now - tick) * 1e3
            tick = now

        if image is None:
            if image_bytes is None:
                raise IdentifyError("no photo given")
            image = decode_image(bytes(image_bytes), name=name)
        lap("decode")
        signature = self.signature_of(image, mask)
        nb_q = spatial_neighbours(signature.keypoints, self.gv_alpha)
        lap("signature")
        self._refresh_if_stale()
        admissible = None
        if lat is not None and lon is not None:
            admissible = self.admissible_image_ids(lat, lon, radius)
        lap("geo_filter")
        found = self.index.search(signature.bow, self.candidates, admissible)
        lap("bow_search")
        loaded = self._load_candidates(found.ids)
        lap("load")
        order = [int(i) for i in found.ids if int(i) in loaded]
        sims = {int(i): float(s) for i, s in zip(found.ids, found.similarities)}
        databases = [loaded[i] for i in order]
        inputs = [(db.descriptors, db.neighbours if db.neighbours is not None
                   else spatial_neighbours(db.keypoints, self.gv_alpha)) for db in databases]
        verified = batched_geometric_verification(signature.keypoints, signature.descriptors, nb_q, inputs,
                                                  self.gv_alpha, self.gv_rho)
        scored = list(zip(databases, verified))
        lap("gv")
        best_per_tree: dict[int, tuple[int, float, _DatabaseSignature, np.ndarray]] = {}
        for db, pairs in scored:
            key = (len(pairs), sims[db.image_id])
            current = best_per_tree.get(db.tree_id)
            if current is None or key > (current[0], current[1]):
                best_per_tree[db.tree_id] = (len(pairs), sims[db.image_id], db, pairs)
        ranked = sorted(best_per_tree.values(), key=lambda t: (-t[0], -t[1], t[2].tree_id))[: int(top_k)]
        candidates = []
        for rank, (score, sim, db, pairs) in enumerate(ranked, start=1):
            coords = np.concatenate([signature.keypoints[pairs[:, 0], :2], db.keypoints[pairs[:, 1], :2]],
                                    axis=1).astype(np.float32) if len(pairs) else np.zeros((0, 4), np.float32)
            candidates.append(Candidate(rank, db.tree_id, db.tree_ref, db.surface_id, db.surface_label,
                                        db.image_id, int(score), sim, coords, np.asarray(pairs, np.int32)))
        threshold, source = self.current_threshold()
        novel = not candidates or candidates[0].score < threshold
        lap("aggregate")
        timings["total"] = (time.perf_counter() - t0) * 1e3
        result = IdentifyResult(
            novel=novel, threshold=threshold, threshold_source=source, candidates=candidates,
            timings_ms=timings, query_keypoints=len(signature.keypoints),
            query_size=(int(image.shape[1]), int(image.shape[0])), searched=len(databases),
            admissible_images=None if admissible is None else int(len(admissible)),
            descriptor_model=self.descriptor_model)
        if log:
            with self.store.session() as session:
                session.add(IdentificationLog(key_id=key_id, result=result.to_dict(include_matches=False),
                                              novel=novel, latency_ms=timings["total"]))
        return result

    def status(self) -> dict[str, Any]:
        """For /readyz and /metrics: enrolled images, index kind/size/generation, threshold, model."""
        with self.store.sessionmaker() as session:
            images = session.scalar(select(func.count()).select_from(ImageRecord)) or 0
            trees = session.scalar(select(func.count()).select_from(Tree)) or 0
            surfaces = session.scalar(select(func.count()).select_from(Surface)) or 0
            current = session.scalar(select(func.count()).select_from(SignatureRecord).where(
                SignatureRecord.descriptor_model == self.descriptor_model,
                SignatureRecord.vocabulary_version == self.vocabulary_version)) or 0
        threshold, source = self.current_threshold()
        return {
            "trees": int(trees), "surfaces": int(surfaces), "images": int(images),
            "indexed_images": self.index.ntotal, "stale_images": int(images) - int(current),
            "index_kind": self.index.kind, "index_generation": self.index.generation,
            "database_generation": self.store.index_generation(),
            "descriptor_model": self.descriptor_model, "vocabulary_version": self.vocabulary_version,
            "threshold": threshold, "threshold_source": source, "candidates": self.candidates,
            "radius_km": self.radius_km, "gv_alpha": self.gv_alpha, "gv_rho": self.gv_rho,
        }


def draw_matches(image_a: np.ndarray, image_b: np.ndarray, matches: np.ndarray, *,
                 max_side: int = 800) -> bytes:
    """A PNG of two photos side by side with a line per match.

    image_a, image_b (H, W, 3) or (H, W) uint8; matches (M, 4) rows (xa, ya, xb, yb) in each
    photo's own pixels (as `Candidate.matches`). Each photo is scaled to at most max_side pixels.
    """
    import cv2

    def prepared(img: np.ndarray) -> tuple[np.ndarray, float]:
        img = np.asarray(img)
        if img.dtype != np.uint8 or img.ndim not in (2, 3):
            raise ValueError(f"images must be (H, W) or (H, W, 3) uint8, got {img.dtype} {img.shape}")
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        scale = min(1.0, max_side / max(img.shape[:2]))
        if scale < 1.0:
            img = cv2.resize(img, (max(1, round(img.shape[1] * scale)), max(1, round(img.shape[0] * scale))),
                             interpolation=cv2.INTER_AREA)
        return img, scale

    a, sa = prepared(image_a)
    b, sb = prepared(image_b)
    height = max(a.shape[0], b.shape[0])
    canvas = np.zeros((height, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1]:] = b
    m = np.asarray(matches, np.float64).reshape(-1, 4)
    rng = np.random.default_rng(0)
    for xa, ya, xb, yb in m:
        colour = tuple(int(c) for c in rng.integers(64, 256, 3))
        pa = (int(round(xa * sa)), int(round(ya * sa)))
        pb = (int(round(xb * sb)) + a.shape[1], int(round(yb * sb)))
        cv2.line(canvas, pa, pb, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, pa, 3, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, pb, 3, colour, 1, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", canvas)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()
