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

import io
import json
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

from indexer.bow_index import (
    DEFAULT_IVF_THRESHOLD,
    BowIndex,
    Consistency,
    ensure_consistent,
)
from indexer.store import (
    SETTING_THRESHOLD,
    SETTING_VOCABULARY,
    EnrollmentItem,
    IdentificationLog,
    ImageRecord,
    SignatureRecord,
    Store,
    Surface,
    Tree,
    VocabularyRecord,
    decode_descriptors,
    decode_keypoints,
    encode_bow,
    encode_descriptors,
    encode_keypoints,
    sha256_bytes,
)

DEFAULT_CANDIDATES = 200
DEFAULT_TOP_K = 5
DEFAULT_RADIUS_KM = 5.0
# Used until `barkid calibrate` stores one: a GV score (verified matches) that random pairs of
# different bark surfaces rarely reach with SIFT on the synthetic data.
DEFAULT_THRESHOLD = 12.0
GV_ALPHA = 15
GV_RHO = 0.33
EARTH_RADIUS_KM = 6371.0088


class IdentifyError(ValueError):
    """Bad input to enrollment / identification (the service answers 4xx); nothing was written."""


class UnknownSurface(LookupError):
    """The surface id does not exist."""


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
    verified match in the query photo and in the enrolled photo (their own pixel frames).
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

    def to_dict(self, include_matches: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {
            "rank": self.rank, "tree_id": self.tree_id, "tree_ref": self.tree_ref,
            "surface_id": self.surface_id, "surface_label": self.surface_label,
            "image_id": self.image_id, "score": int(self.score),
            "bow_similarity": round(float(self.bow_similarity), 6),
            "verified_matches": int(len(self.matches)),
        }
        if include_matches:
            out["matches"] = [
                {"query": [round(float(r[0]), 2), round(float(r[1]), 2)],
                 "image": [round(float(r[2]), 2), round(float(r[3]), 2)]}
                for r in self.matches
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


def save_vocabulary(store: Store, vocabulary: Any, *, activate: bool = True,
                    path: Path | None = None) -> VocabularyRecord:
    """Store `vocabulary` (an `indexer.vocabulary.Vocabulary`) in the vocabularies table.

    The blob is the bytes of its `save` file; with `activate` it becomes the active vocabulary of
    its descriptor model. Re-storing the same version replaces the row.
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
    return row


def load_vocabulary(store: Store, descriptor_model: str, version: str | None = None) -> Any:
    """The active (or given) vocabulary of `descriptor_model`; raises NotReady when there is none."""
    from indexer.vocabulary import Vocabulary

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


# ------------------------------------------------------------------------------------ identifier


@dataclass
class _Catalogue:
    """image id -> (surface id, tree id) for every indexed image, at one index generation."""

    generation: int
    image_ids: np.ndarray  # (n,) int64, sorted
    surface_ids: np.ndarray  # (n,) int64
    tree_ids: np.ndarray  # (n,) int64


class Identifier:
    """Enrolls photos and identifies query photos against one database + BoW index.

    Thread-safe: enrollments are serialised by a lock; identifications run concurrently with
    each other (the index has its own lock for the microseconds it is touched).
    """

    def __init__(self, store: Store, backend: Any, signature_conf: Any, vocabulary: Any,
                 index: BowIndex, *, candidates: int = DEFAULT_CANDIDATES,
                 threshold: float | None = None, radius_km: float = DEFAULT_RADIUS_KM,
                 gv_alpha: int = GV_ALPHA, gv_rho: float = GV_RHO) -> None:
        self.store = store
        self.backend = backend
        self.signature_conf = signature_conf
        self.vocabulary = vocabulary
        self.index = index
        self.candidates = int(candidates)
        self.threshold_override = threshold
        self.radius_km = float(radius_km)
        self.gv_alpha = gv_alpha
        self.gv_rho = gv_rho
        self._write_lock = threading.RLock()
        self._batch_depth = 0
        self._dirty = False
        self._catalogue: _Catalogue | None = None

    @property
    def descriptor_model(self) -> str:
        return str(self.backend.model_id)

    @classmethod
    def open(cls, store: Store, *, descriptor: str = "sift", precision: str = "int8",
             weights_dir: Path | None = None, index_path: Path | None = None,
             candidates: int = DEFAULT_CANDIDATES, threshold: float | None = None,
             radius_km: float = DEFAULT_RADIUS_KM, ivf_threshold: int = DEFAULT_IVF_THRESHOLD,
             backend: Any = None, signature_conf: Any = None) -> Identifier:
        """The identifier of a service: backend + preset, the active vocabulary, a consistent index.

        Raises NotReady when the database has no vocabulary for the backend's model.
        Runs `ensure_consistent` (the index is rebuilt from the database when needed).
        """
        raise NotImplementedError

    # ---------------------------------------------------------------- thresholds
    def current_threshold(self) -> tuple[float, str]:
        """(threshold, source): the constructor override, else the calibrated one, else the default."""
        raise NotImplementedError

    # ---------------------------------------------------------------- index upkeep
    def ensure_consistent(self) -> Consistency:
        """Check the index against the database; rebuild it from the database when they differ."""
        raise NotImplementedError

    @contextmanager
    def batch(self) -> Iterator[None]:
        """Defer index saves to the end of the block (bulk enrollment); the database still commits
        every image on its own, so a crash inside the block loses nothing acknowledged."""
        raise NotImplementedError
        yield

    def flush(self) -> None:
        """Save the index if it has unsaved changes."""
        raise NotImplementedError

    # ---------------------------------------------------------------- enrollment
    def enroll_image(self, surface_id: int, image_bytes: bytes, name: str = "upload", *,
                     image: np.ndarray | None = None, mask: np.ndarray | None = None,
                     enrollment_item_id: int | None = None) -> int:
        """Enroll one photo on an existing surface; returns the new image id.

        `image` (H, W, 3) uint8 BGR when the caller already decoded `image_bytes`; `mask` (H, W)
        uint8 255 = bark. With `enrollment_item_id`, that item is marked done with the image id
        in the same transaction. Raises ImageError (bad bytes), UnknownSurface, DuplicateImage.
        """
        raise NotImplementedError

    def delete_images(self, image_ids: Iterable[int]) -> int:
        """Delete images (rows, signatures) and their index entries; returns how many existed."""
        raise NotImplementedError

    def delete_surface(self, surface_id: int) -> int:
        """Delete a surface with its images; returns the number of images removed."""
        raise NotImplementedError

    def delete_tree(self, tree_id: int) -> int:
        """Delete a tree with its surfaces and images; returns the number of images removed."""
        raise NotImplementedError

    def reindex(self, *, progress: bool = True) -> int:
        """Recompute every image's signature with the current backend and vocabulary.

        Needs the photos: uses `image_loader(image_id) -> bytes` ... (see enroll.reindex).
        """
        raise NotImplementedError

    # ---------------------------------------------------------------- identification
    def identify(self, image_bytes: bytes, *, top_k: int = DEFAULT_TOP_K, lat: float | None = None,
                 lon: float | None = None, radius_km: float | None = None,
                 image: np.ndarray | None = None, key_id: int | None = None, log: bool = True,
                 name: str = "upload") -> IdentifyResult:
        """Identify one photo (see the module docstring for the stages).

        lat/lon in degrees: only trees within `radius_km` (default: the identifier's) or without a
        location are searched. With `log`, the query is written to the identification log with
        `key_id`. Raises ImageError for bad bytes, IdentifyError for bad arguments.
        """
        raise NotImplementedError

    def status(self) -> dict[str, Any]:
        """For /readyz and /metrics: enrolled images, index kind/size/generation, threshold, model."""
        raise NotImplementedError


def draw_matches(image_a: np.ndarray, image_b: np.ndarray, matches: np.ndarray, *,
                 max_side: int = 800) -> bytes:
    """A PNG of two photos side by side with a line per match.

    image_a, image_b (H, W, 3) or (H, W) uint8; matches (M, 4) rows (xa, ya, xb, yb) in each
    photo's own pixels (as `Candidate.matches`). Each photo is scaled to at most max_side pixels.
    """
    raise NotImplementedError
