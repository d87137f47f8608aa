"""The barkid database: trees, surfaces, photos and their signatures, plus the service's own
bookkeeping (API keys, enrollment jobs, identification log, settings).

Layout (one row per thing, like COLMAP's ``database.db``: arrays are stored as raw little-endian
blobs next to their shape, so any language can read them back without pickle):

- ``trees``: a physical tree. ``external_ref`` is the caller's id (e.g. ``EL-tree-5``), unique.
  ``latitude`` / ``longitude`` in degrees (WGS84) or NULL; ``metadata`` free JSON.
- ``surfaces``: one framed bark area of a tree (``label`` e.g. ``EL-tree-5_frame-1``).
- ``images``: one photo of a surface. ``sha256`` of the uploaded bytes, unique per surface;
  ``width`` / ``height`` in pixels, ``bytes`` the upload size.
  ``path`` / ``mask_path``: the stored photo (and bark mask) under the data dir, content-addressed.
- ``signatures``: the visual signature of an image for one descriptor model:
  ``keypoints`` float32 (n, 4) rows (x, y, size, angle) in the photo's pixel frame, ``n`` rows;
  ``descriptors`` a (``descriptor_rows``, ``descriptor_cols``) array of ``descriptor_dtype``
  (``uint8`` for SIFT, whose values are integers 0..255, ``float16`` for learned l2-normalised
  descriptors); ``bow`` float32 (k,) TF-IDF l2-normalised vector of ``vocabulary_version``.
  ``neighbours``: int16 (n, a) the a = min(alpha, n − 1) spatial nearest keypoints of each keypoint
  (GV's neighbourhoods, computed once at enrollment), ``neighbours_alpha`` the alpha used.
  One row per (image, descriptor model).
- ``vocabularies``: a BoW vocabulary (``version``, ``descriptor_model``, ``k``) stored as the bytes
  of its ``Vocabulary.save`` file (``blob``); ``path`` where it was loaded from, informational.
- ``models``: descriptor networks known to the service (``name``, ``precision``, ``sha256``, ``path``).
- ``api_keys``: only the sha256 of a key is stored; ``role`` is identify | enroll | admin.
- ``enrollment_jobs`` / ``enrollment_items``: bulk enrollments, one item per uploaded file; an
  item's ``image_id`` is set in the same transaction that inserts the image (see identify.py).
- ``identification_log``: every query: time, key, result JSON, novel flag, latency.
- ``settings``: key/value strings: ``threshold``, ``index_generation``, active vocabulary, ...

SQLite is the default (``./data/barkid.sqlite``) with foreign keys ON, WAL journal and
``synchronous=FULL`` set on every connection; nothing here is SQLite-only, so a PostgreSQL URL works
by configuration. The schema is created by Alembic (``upgrade_database``), never by ``create_all``
in the service.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
    create_engine,
    event,
    select,
)
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, relationship, sessionmaker

DEFAULT_DATA_DIR = Path("data")
DEFAULT_DATABASE_URL = "sqlite:///./data/barkid.sqlite"
ROLES = ("identify", "enroll", "admin")
JOB_STATUSES = ("queued", "running", "done", "failed")
ITEM_STATUSES = ("queued", "running", "done", "failed")

# Keys of the settings table used by the indexer.
SETTING_THRESHOLD = "threshold"
SETTING_THRESHOLD_INFO = "threshold_calibration"  # JSON: rates, counts, target, time
SETTING_INDEX_GENERATION = "index_generation"
SETTING_VOCABULARY = "vocabulary_version"  # active vocabulary version (of the active model)
SETTING_DESCRIPTOR_MODEL = "descriptor_model"  # model_id the signatures were computed with


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    pass


class Tree(Base):
    __tablename__ = "trees"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    external_ref: Mapped[str] = mapped_column(String(200), unique=True)
    species: Mapped[str | None] = mapped_column(String(200), nullable=True)
    latitude: Mapped[float | None] = mapped_column(Float, nullable=True)
    longitude: Mapped[float | None] = mapped_column(Float, nullable=True)
    metadata_: Mapped[dict[str, Any]] = mapped_column("metadata", JSON, default=dict)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    surfaces: Mapped[list[Surface]] = relationship(
        back_populates="tree", cascade="all, delete-orphan", passive_deletes=True
    )


class Surface(Base):
    __tablename__ = "surfaces"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tree_id: Mapped[int] = mapped_column(ForeignKey("trees.id", ondelete="CASCADE"), index=True)
    label: Mapped[str] = mapped_column(String(200))
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    tree: Mapped[Tree] = relationship(back_populates="surfaces")
    images: Mapped[list[ImageRecord]] = relationship(
        back_populates="surface", cascade="all, delete-orphan", passive_deletes=True
    )


class ImageRecord(Base):
    __tablename__ = "images"
    __table_args__ = (UniqueConstraint("surface_id", "sha256", name="uq_images_surface_sha256"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    surface_id: Mapped[int] = mapped_column(ForeignKey("surfaces.id", ondelete="CASCADE"), index=True)
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    file_name: Mapped[str | None] = mapped_column(String(500), nullable=True)
    # The uploaded bytes and the optional bark mask, relative to the data dir (for re-indexing
    # after a model change and for drawing matches); content-addressed by sha256.
    path: Mapped[str | None] = mapped_column(String(1000), nullable=True)
    mask_path: Mapped[str | None] = mapped_column(String(1000), nullable=True)
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    bytes: Mapped[int] = mapped_column(Integer)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    surface: Mapped[Surface] = relationship(back_populates="images")
    signatures: Mapped[list[SignatureRecord]] = relationship(
        back_populates="image", cascade="all, delete-orphan", passive_deletes=True
    )


class SignatureRecord(Base):
    __tablename__ = "signatures"
    __table_args__ = (
        UniqueConstraint("image_id", "descriptor_model", name="uq_signatures_image_model"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    image_id: Mapped[int] = mapped_column(ForeignKey("images.id", ondelete="CASCADE"), index=True)
    descriptor_model: Mapped[str] = mapped_column(String(200))
    vocabulary_version: Mapped[str | None] = mapped_column(String(200), nullable=True)
    n: Mapped[int] = mapped_column(Integer)
    keypoints: Mapped[bytes] = mapped_column(LargeBinary)
    descriptor_rows: Mapped[int] = mapped_column(Integer)
    descriptor_cols: Mapped[int] = mapped_column(Integer)
    descriptor_dtype: Mapped[str] = mapped_column(String(16))
    descriptors: Mapped[bytes] = mapped_column(LargeBinary)
    bow: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    # GV's spatial neighbours, precomputed once: int16 (n, neighbours_alpha') blob, the
    # `neighbours_alpha` nearest other keypoints of each keypoint (derived data, recomputed when
    # GV's alpha differs).
    neighbours_alpha: Mapped[int | None] = mapped_column(Integer, nullable=True)
    neighbours: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    image: Mapped[ImageRecord] = relationship(back_populates="signatures")


class VocabularyRecord(Base):
    __tablename__ = "vocabularies"
    __table_args__ = (UniqueConstraint("version", name="uq_vocabularies_version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    version: Mapped[str] = mapped_column(String(200))
    descriptor_model: Mapped[str] = mapped_column(String(200))
    k: Mapped[int] = mapped_column(Integer)
    blob: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    path: Mapped[str | None] = mapped_column(String(1000), nullable=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class ModelRecord(Base):
    __tablename__ = "models"
    __table_args__ = (UniqueConstraint("name", "precision", "sha256", name="uq_models_identity"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    precision: Mapped[str] = mapped_column(String(16))
    sha256: Mapped[str] = mapped_column(String(64))
    path: Mapped[str | None] = mapped_column(String(1000), nullable=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class ApiKey(Base):
    __tablename__ = "api_keys"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    label: Mapped[str | None] = mapped_column(String(200), nullable=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    revoked: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class EnrollmentJob(Base):
    __tablename__ = "enrollment_jobs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    key_id: Mapped[int | None] = mapped_column(
        ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True
    )
    total: Mapped[int] = mapped_column(Integer, default=0)
    done: Mapped[int] = mapped_column(Integer, default=0)
    failed: Mapped[int] = mapped_column(Integer, default=0)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, onupdate=utcnow)

    items: Mapped[list[EnrollmentItem]] = relationship(
        back_populates="job", cascade="all, delete-orphan", passive_deletes=True,
        order_by="EnrollmentItem.id",
    )


class EnrollmentItem(Base):
    __tablename__ = "enrollment_items"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("enrollment_jobs.id", ondelete="CASCADE"), index=True)
    file_name: Mapped[str] = mapped_column(String(1000))
    status: Mapped[str] = mapped_column(String(16), default="queued")
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    # Where the uploaded bytes wait until processed (relative to the data dir), and their target.
    staged_path: Mapped[str | None] = mapped_column(String(1000), nullable=True)
    tree_ref: Mapped[str | None] = mapped_column(String(200), nullable=True)
    surface_label: Mapped[str | None] = mapped_column(String(200), nullable=True)
    surface_id: Mapped[int | None] = mapped_column(
        ForeignKey("surfaces.id", ondelete="SET NULL"), nullable=True
    )
    image_id: Mapped[int | None] = mapped_column(
        ForeignKey("images.id", ondelete="SET NULL"), nullable=True
    )
    updated: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, onupdate=utcnow)

    job: Mapped[EnrollmentJob] = relationship(back_populates="items")


class IdentificationLog(Base):
    __tablename__ = "identification_log"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    time: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, index=True)
    key_id: Mapped[int | None] = mapped_column(
        ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True
    )
    result: Mapped[dict[str, Any]] = mapped_column(JSON)
    novel: Mapped[bool] = mapped_column(Boolean)
    latency_ms: Mapped[float] = mapped_column(Float)


class Setting(Base):
    __tablename__ = "settings"

    key: Mapped[str] = mapped_column(String(200), primary_key=True)
    value: Mapped[str] = mapped_column(Text)
    updated: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, onupdate=utcnow)


# --------------------------------------------------------------------------------------------
# Engine and sessions


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    """Every SQLite connection: foreign keys enforced, WAL journal, fsync on every commit."""
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=FULL")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.close()


def sqlite_path(url: str) -> Path | None:
    """The file of a SQLite URL, or None for other databases / in-memory SQLite."""
    parsed = make_url(url)
    if not parsed.drivername.startswith("sqlite") or not parsed.database or parsed.database == ":memory:":
        return None
    return Path(parsed.database)


def make_engine(url: str = DEFAULT_DATABASE_URL, **kwargs: Any) -> Engine:
    """An engine for `url`; for SQLite the file's folder is created and the pragmas are set."""
    path = sqlite_path(url)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        kwargs.setdefault("connect_args", {"check_same_thread": False, "timeout": 30})
    engine = create_engine(url, **kwargs)
    if engine.dialect.name == "sqlite":
        event.listen(engine, "connect", _sqlite_pragmas)
    return engine


MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"


def alembic_config(url: str = DEFAULT_DATABASE_URL) -> Any:
    """The Alembic config of barkid's migrations (no alembic.ini needed) for database `url`."""
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def upgrade_database(url: str = DEFAULT_DATABASE_URL, revision: str = "head") -> None:
    """Run ``alembic upgrade head`` on `url` programmatically (the service does this on start)."""
    from alembic import command

    path = sqlite_path(url)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
    command.upgrade(alembic_config(url), revision)


def default_index_path(url: str, data_dir: Path | None = None) -> Path:
    """Where the FAISS BoW index lives: beside a SQLite file, else in the data dir."""
    path = sqlite_path(url)
    if path is not None:
        return path.with_name(path.stem + ".bow.faiss")
    return Path(data_dir or DEFAULT_DATA_DIR) / "barkid.bow.faiss"


class Store:
    """The database of one service: an engine, a session factory and the settings helpers.

    `upgrade` runs the migrations first (the default); pass False when the caller already did.
    """

    def __init__(self, url: str = DEFAULT_DATABASE_URL, data_dir: Path | str | None = None,
                 *, upgrade: bool = True) -> None:
        self.url = url
        self.data_dir = Path(data_dir) if data_dir is not None else DEFAULT_DATA_DIR
        if upgrade:
            upgrade_database(url)
        self.engine = make_engine(url)
        self.sessionmaker = sessionmaker(self.engine, expire_on_commit=False)

    @property
    def index_path(self) -> Path:
        return default_index_path(self.url, self.data_dir)

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session in one transaction: committed on success, rolled back on any exception."""
        with self.sessionmaker() as session, session.begin():
            yield session

    def get_setting(self, key: str, default: str | None = None, session: Session | None = None) -> str | None:
        if session is not None:
            row = session.get(Setting, key)
            return row.value if row is not None else default
        with self.sessionmaker() as own:
            row = own.get(Setting, key)
            return row.value if row is not None else default

    def set_setting(self, key: str, value: Any, session: Session | None = None) -> None:
        """Store `value` (str as is, anything else as JSON) under `key`."""
        text = value if isinstance(value, str) else json.dumps(value)
        if session is None:
            with self.session() as own:
                self.set_setting(key, text, own)
            return
        row = session.get(Setting, key)
        if row is None:
            session.add(Setting(key=key, value=text))
        else:
            row.value = text
        session.flush()

    def get_json_setting(self, key: str, default: Any = None, session: Session | None = None) -> Any:
        text = self.get_setting(key, None, session)
        return default if text is None else json.loads(text)

    def index_generation(self, session: Session | None = None) -> int:
        return int(self.get_setting(SETTING_INDEX_GENERATION, "0", session) or 0)

    def bump_index_generation(self, session: Session) -> int:
        """Increment the index generation inside `session`'s transaction; returns the new value."""
        generation = self.index_generation(session) + 1
        self.set_setting(SETTING_INDEX_GENERATION, str(generation), session)
        return generation

    def dispose(self) -> None:
        self.engine.dispose()


# --------------------------------------------------------------------------------------------
# Array blobs


def encode_keypoints(keypoints: np.ndarray) -> bytes:
    """(N, 4) float32 (x, y, size, angle) -> little-endian bytes."""
    kp = np.asarray(keypoints, dtype="<f4")
    if kp.ndim != 2 or kp.shape[1] != 4:
        raise ValueError(f"keypoints must be (N, 4), got {kp.shape}")
    return np.ascontiguousarray(kp).tobytes()


def decode_keypoints(blob: bytes, n: int) -> np.ndarray:
    """bytes -> (n, 4) float32."""
    return np.frombuffer(blob, dtype="<f4").reshape(n, 4)


def compact_descriptor_dtype(descriptors: np.ndarray) -> str:
    """uint8 when every value is an integer in 0..255 (SIFT), else float16 (learned, l2-normalised)."""
    d = np.asarray(descriptors)
    if d.dtype == np.uint8:
        return "uint8"
    if d.size == 0 or (d.min() >= 0 and d.max() <= 255 and np.all(d == np.round(d))):
        return "uint8"
    return "float16"


def encode_descriptors(descriptors: np.ndarray, dtype: str | None = None) -> tuple[int, int, str, bytes]:
    """(N, D) -> (rows, cols, dtype name, little-endian bytes); dtype defaults to the compact one."""
    d = np.asarray(descriptors)
    if d.ndim != 2:
        raise ValueError(f"descriptors must be (N, D), got {d.shape}")
    dtype = dtype or compact_descriptor_dtype(d)
    arr = np.ascontiguousarray(d.astype(np.dtype(dtype).newbyteorder("<")))
    return int(d.shape[0]), int(d.shape[1]), dtype, arr.tobytes()


def decode_descriptors(rows: int, cols: int, dtype: str, blob: bytes) -> np.ndarray:
    """-> (rows, cols) float32."""
    return np.frombuffer(blob, dtype=np.dtype(dtype).newbyteorder("<")).reshape(rows, cols).astype(np.float32)


def encode_bow(bow: np.ndarray) -> bytes:
    """(k,) -> float32 little-endian bytes."""
    return np.ascontiguousarray(np.asarray(bow, dtype="<f4").ravel()).tobytes()


def decode_bow(blob: bytes) -> np.ndarray:
    """bytes -> (k,) float32."""
    return np.frombuffer(blob, dtype="<f4").astype(np.float32)


# --------------------------------------------------------------------------------------------
# API keys


def hash_api_key(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def create_api_key(session: Session, role: str, label: str | None = None) -> tuple[str, ApiKey]:
    """A new random key for `role`; only its hash is stored. Returns (the key, its row)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; expected one of {ROLES}")
    key = "bk_" + secrets.token_urlsafe(32)
    row = ApiKey(key_hash=hash_api_key(key), role=role, label=label)
    session.add(row)
    session.flush()
    return key, row


def find_api_key(session: Session, key: str) -> ApiKey | None:
    """The active (not revoked) row of `key`, or None."""
    row = session.scalars(select(ApiKey).where(ApiKey.key_hash == hash_api_key(key))).first()
    if row is None or row.revoked is not None:
        return None
    return row


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def fsync_dir(path: Path) -> None:
    """fsync a directory so a rename inside it survives a power cut (no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def encode_neighbours(neighbours: np.ndarray) -> bytes:
    """(N, a) int -> int16 little-endian bytes (keypoint indices < 32768)."""
    nb = np.asarray(neighbours)
    if nb.size and int(nb.max()) > np.iinfo(np.int16).max:
        raise ValueError("too many keypoints for int16 neighbour indices")
    return np.ascontiguousarray(nb.astype("<i2")).tobytes()


def decode_neighbours(blob: bytes, n: int) -> np.ndarray:
    """bytes -> (n, a) int32."""
    flat = np.frombuffer(blob, dtype="<i2")
    a = flat.size // n if n else 0
    return flat.reshape(n, a).astype(np.int32)
