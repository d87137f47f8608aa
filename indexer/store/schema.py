"""The barkid database: trees, surfaces, photos and their signatures, plus the service's own
bookkeeping (API keys, enrollment jobs, identification log, settings).

Layout (one row per thing, like COLMAP's ``database.db``: arrays are stored as raw little-endian
blobs next to their shape, so any language can read them back without pickle):

- ``trees``: a physical tree. ``external_ref`` is the caller's id (e.g. ``EL-tree-5``), unique.
  ``latitude`` / ``longitude`` in degrees (WGS84) or NULL; ``metadata`` free JSON.
  ``version`` counts the edits of these fields (the API's ETag), ``updated_at`` the last one.
- ``surfaces``: one framed bark area of a tree (``label`` e.g. ``EL-tree-5_frame-1``), the label
  unique per tree.
- ``images``: one photo of a surface. ``sha256`` of the uploaded bytes, unique per surface;
  ``width`` / ``height`` in pixels, ``bytes`` the upload size.
  ``path`` / ``mask_path``: the stored photo (and bark mask) under the data dir, content-addressed.
- ``signatures``: the visual signature of an image for one descriptor model:
  ``keypoints`` float32 (n, 4) rows (x, y, size, angle) in the photo's pixel frame, ``n`` rows;
  ``descriptors`` a (``descriptor_rows``, ``descriptor_cols``) array of ``descriptor_dtype``
  (``uint8`` for SIFT, whose values are integers 0..255, ``float16`` for learned l2-normalised
  descriptors); ``bow`` float32 (k,) TF-IDF l2-normalised vector of ``vocabulary_version``, in
  ``signature_bows`` (one row per signature that has one), apart from the descriptors.
  ``neighbours``: int16 (n, a) the a = min(alpha, n − 1) spatial nearest keypoints of each keypoint
  (GV's neighbourhoods, computed once at enrollment), ``neighbours_alpha`` the alpha used.
  One row per (image, descriptor model).
- ``vocabularies``: a BoW vocabulary (``version``, ``descriptor_model``, ``k``) stored as the bytes
  of its ``Vocabulary.save`` file (``blob``); ``path`` where it was loaded from, informational.
- ``models``: descriptor networks known to the service (``name``, ``precision``, ``sha256``, ``path``).
- ``api_keys``: only the sha256 of a key is stored; ``role`` is identify | enroll | admin.
- ``enrollment_jobs`` / ``enrollment_items``: bulk enrollments, one item per uploaded file; an
  item's ``image_id`` is set in the same transaction that inserts the image (see identify.py).
  ``lease_owner`` / ``lease_until``: the one process working a job (or sending its callback).
- ``identification_log``: every query: time, key, result JSON, novel flag, latency, the kept query photo.
- ``identification_candidates``: (identification, tree, score) of every tree an identification
  saw at or above the threshold: the trees' sightings, indexed by tree.
- ``idempotency_keys``: the answer to a POST sent with an ``Idempotency-Key`` (per API key): the
  request's fingerprint, ``in_flight`` until the answer is stored, kept until ``expires_at``.
- ``index_changes``: the index change log: generation → the photos it added or removed.
- ``recalibrations``: the threshold recalibrated from the gallery's impostor scores, one leased
  job at a time (``active`` unique while queued or running).
- ``settings``: key/value strings: ``threshold``, ``index_generation``, active vocabulary, ...

SQLite is the default (``<data dir>/barkid.sqlite``, `indexer.store.database.default_database_url`) with foreign keys ON, WAL journal and
``synchronous=FULL`` set on every connection; PostgreSQL works as well (tested alike: ids are
BIGINT there, blobs ``bytea``; docs/operations.md#postgresql). The schema is created by Alembic (``upgrade_database``), never by ``create_all``
in the service.
"""


from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

# Lowest first: a key may do what its role and every lower role may (`app.security.Role`).
ROLES = ("lookup", "identify", "enroll", "admin")
JOB_STATUSES = ("queued", "running", "done", "failed")
ITEM_STATUSES = ("queued", "running", "done", "failed")

# Row ids span 64 bits on both databases, as the API's ids do (1 .. 2**63 - 1): SQLite's INTEGER
# PRIMARY KEY is 64-bit already (and must be spelled INTEGER to be the rowid), PostgreSQL's INTEGER
# is 32-bit, so there ids and the foreign keys to them are BIGINT (migration 0003).
RowIdType = Integer().with_variant(BigInteger(), "postgresql")

# The tables whose ids clients see are AUTOINCREMENT on SQLite (migration 0007): a deleted row's id
# is never given to another row (SQLite's plain rowid reuses the highest id once it is deleted);
# PostgreSQL's id sequences never go back.
NEVER_REUSED = {"sqlite_autoincrement": True}


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    pass


class Tree(Base):
    __tablename__ = "trees"
    __table_args__ = NEVER_REUSED

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    external_ref: Mapped[str] = mapped_column(String(200), unique=True)
    species: Mapped[str | None] = mapped_column(String(200), nullable=True)
    latitude: Mapped[float | None] = mapped_column(Float, nullable=True)
    longitude: Mapped[float | None] = mapped_column(Float, nullable=True)
    metadata_: Mapped[dict[str, Any]] = mapped_column("metadata", JSON, default=dict)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # Bumped by every edit of the fields above (`catalogue.update_tree`): the API's ETag.
    version: Mapped[int] = mapped_column(Integer, default=1)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, index=True)

    surfaces: Mapped[list[Surface]] = relationship(
        back_populates="tree", cascade="all, delete-orphan", passive_deletes=True
    )


class Surface(Base):
    __tablename__ = "surfaces"
    # A unique index (not a constraint) so that SQLite adds it without rebuilding the table.
    __table_args__ = (Index("uq_surfaces_tree_label", "tree_id", "label", unique=True), NEVER_REUSED)

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    tree_id: Mapped[int] = mapped_column(RowIdType, ForeignKey("trees.id", ondelete="CASCADE"), index=True)
    label: Mapped[str] = mapped_column(String(200))
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    tree: Mapped[Tree] = relationship(back_populates="surfaces")
    images: Mapped[list[ImageRecord]] = relationship(
        back_populates="surface", cascade="all, delete-orphan", passive_deletes=True
    )


class ImageRecord(Base):
    __tablename__ = "images"
    __table_args__ = (UniqueConstraint("surface_id", "sha256", name="uq_images_surface_sha256"), NEVER_REUSED)

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    surface_id: Mapped[int] = mapped_column(RowIdType, ForeignKey("surfaces.id", ondelete="CASCADE"), index=True)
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

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    image_id: Mapped[int] = mapped_column(RowIdType, ForeignKey("images.id", ondelete="CASCADE"), index=True)
    descriptor_model: Mapped[str] = mapped_column(String(200))
    vocabulary_version: Mapped[str | None] = mapped_column(String(200), nullable=True)
    n: Mapped[int] = mapped_column(Integer)
    keypoints: Mapped[bytes] = mapped_column(LargeBinary)
    descriptor_rows: Mapped[int] = mapped_column(Integer)
    descriptor_cols: Mapped[int] = mapped_column(Integer)
    descriptor_dtype: Mapped[str] = mapped_column(String(16))
    descriptors: Mapped[bytes] = mapped_column(LargeBinary)
    # GV's spatial neighbours, precomputed once: int16 (n, neighbours_alpha') blob, the
    # `neighbours_alpha` nearest other keypoints of each keypoint (derived data, recomputed when
    # GV's alpha differs).
    neighbours_alpha: Mapped[int | None] = mapped_column(Integer, nullable=True)
    neighbours: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    image: Mapped[ImageRecord] = relationship(back_populates="signatures")
    # Loaded with the signature (a join), so `bow` reads as a column did, sessions closed or not.
    bow_row: Mapped[SignatureBow | None] = relationship(
        cascade="all, delete-orphan", passive_deletes=True, uselist=False, lazy="joined")

    @property
    def bow(self) -> bytes | None:
        """The BoW blob, float32 (k,) (kept in `signature_bows`; None: no BoW)."""
        return None if self.bow_row is None else self.bow_row.bow

    @bow.setter
    def bow(self, value: bytes | None) -> None:
        if value is None:
            self.bow_row = None
        elif self.bow_row is None:
            self.bow_row = SignatureBow(bow=value)
        else:
            self.bow_row.bow = value


class SignatureBow(Base):
    """The BoW vector of a signature, in a table of its own (migration 0011): an index rebuild
    reads these rows alone. In the signature's row it lay after the descriptor blob, so SQLite
    read every descriptor's overflow pages to reach it."""

    __tablename__ = "signature_bows"

    signature_id: Mapped[int] = mapped_column(
        RowIdType, ForeignKey("signatures.id", ondelete="CASCADE"), primary_key=True)
    bow: Mapped[bytes] = mapped_column(LargeBinary)


class VocabularyRecord(Base):
    __tablename__ = "vocabularies"
    __table_args__ = (UniqueConstraint("version", name="uq_vocabularies_version"),)

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    version: Mapped[str] = mapped_column(String(200))
    descriptor_model: Mapped[str] = mapped_column(String(200))
    k: Mapped[int] = mapped_column(Integer)
    blob: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    path: Mapped[str | None] = mapped_column(String(1000), nullable=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class ModelRecord(Base):
    __tablename__ = "models"
    __table_args__ = (UniqueConstraint("name", "precision", "sha256", name="uq_models_identity"),)

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    precision: Mapped[str] = mapped_column(String(16))
    sha256: Mapped[str] = mapped_column(String(64))
    path: Mapped[str | None] = mapped_column(String(1000), nullable=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class ApiKey(Base):
    __tablename__ = "api_keys"
    __table_args__ = NEVER_REUSED

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    label: Mapped[str | None] = mapped_column(String(200), nullable=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    revoked: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    # None = never expires; refused from this instant on.
    expires_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    # When the key was last accepted, to the minute (`indexer.store.keys.LAST_USED_RESOLUTION`).
    last_used_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class EnrollmentJob(Base):
    __tablename__ = "enrollment_jobs"
    __table_args__ = NEVER_REUSED

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    key_id: Mapped[int | None] = mapped_column(
        RowIdType, ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True
    )
    total: Mapped[int] = mapped_column(Integer, default=0)
    done: Mapped[int] = mapped_column(Integer, default=0)
    failed: Mapped[int] = mapped_column(Integer, default=0)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, onupdate=utcnow)
    # The job whose failed or cancelled items this job enrolls again (POST .../retry).
    retry_of: Mapped[int | None] = mapped_column(RowIdType, nullable=True)
    # POSTed the job summary once the job ends; `callback` is the delivery record (state, attempts, last answer).
    callback_url: Mapped[str | None] = mapped_column(String(2000), nullable=True)
    callback: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    # The process working the job (its worker, or its callback sender once ended) and until when;
    # renewed while it works, free (null) or expired for any other process to take (migration 0008).
    lease_owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_until: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)

    items: Mapped[list[EnrollmentItem]] = relationship(
        back_populates="job", cascade="all, delete-orphan", passive_deletes=True,
        order_by="EnrollmentItem.id",
    )


class EnrollmentItem(Base):
    __tablename__ = "enrollment_items"
    # The items of one job by status, in upload order (GET /v1/enrollments/{id}/items?status=...).
    __table_args__ = (Index("ix_enrollment_items_job_status", "job_id", "status", "id"), NEVER_REUSED)

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    job_id: Mapped[int] = mapped_column(RowIdType, ForeignKey("enrollment_jobs.id", ondelete="CASCADE"), index=True)
    file_name: Mapped[str] = mapped_column(String(1000))
    status: Mapped[str] = mapped_column(String(16), default="queued")
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    # Where the uploaded bytes wait until processed (relative to the data dir), and their target.
    staged_path: Mapped[str | None] = mapped_column(String(1000), nullable=True)
    tree_ref: Mapped[str | None] = mapped_column(String(200), nullable=True)
    surface_label: Mapped[str | None] = mapped_column(String(200), nullable=True)
    surface_id: Mapped[int | None] = mapped_column(
        RowIdType, ForeignKey("surfaces.id", ondelete="SET NULL"), nullable=True
    )
    image_id: Mapped[int | None] = mapped_column(
        RowIdType, ForeignKey("images.id", ondelete="SET NULL"), nullable=True
    )
    updated: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, onupdate=utcnow)

    job: Mapped[EnrollmentJob] = relationship(back_populates="items")


class IdentificationLog(Base):
    __tablename__ = "identification_log"
    __table_args__ = NEVER_REUSED

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    time: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, index=True)
    key_id: Mapped[int | None] = mapped_column(
        RowIdType, ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True
    )
    result: Mapped[dict[str, Any]] = mapped_column(JSON)
    novel: Mapped[bool] = mapped_column(Boolean)
    latency_ms: Mapped[float] = mapped_column(Float)
    # The query photo (under the data dir) while kept, for drawing its matches; null when not kept.
    photo_path: Mapped[str | None] = mapped_column(String(500), nullable=True)
    photo_expires_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True, index=True)


class IndexChangeRecord(Base):
    """One photo added to or removed from the enrolled set by the commit that moved
    ``index_generation`` to `generation` (``change`` add | remove), or ``all`` (image_id null):
    that generation changed what cannot be listed (a reindex), so a process catching up rebuilds.
    Written in the transaction of the bump; a process whose index is at generation g applies the
    rows of g+1 … (`indexer.store.index_changes`). Old rows are pruned."""

    __tablename__ = "index_changes"
    __table_args__ = NEVER_REUSED

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    generation: Mapped[int] = mapped_column(RowIdType, index=True)
    image_id: Mapped[int | None] = mapped_column(RowIdType, nullable=True)
    change: Mapped[str] = mapped_column(String(8))


class IdentificationCandidate(Base):
    """A tree at or above the threshold in one logged identification (a sighting of it): written
    with the log row, so a tree's sightings are read by the index on (tree, identification)
    instead of from every row's result JSON. `key_id` is the log row's, for a key's own listing.
    No foreign key to the tree: a tree deleted meanwhile must not fail the identification, and its
    id is never given again."""

    __tablename__ = "identification_candidates"
    __table_args__ = (
        Index("ix_identification_candidates_tree", "tree_id", "identification_id"),
        Index("ix_identification_candidates_tree_key", "tree_id", "key_id", "identification_id"),
    )

    identification_id: Mapped[int] = mapped_column(
        RowIdType, ForeignKey("identification_log.id", ondelete="CASCADE"), primary_key=True)
    tree_id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    key_id: Mapped[int | None] = mapped_column(
        RowIdType, ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True)
    score: Mapped[float] = mapped_column(Float)


class IdempotencyRecord(Base):
    """One `Idempotency-Key` of one API key: the fingerprint (sha256 hex of method, path and
    query, body and key id) of the request that used it, and once answered its status, headers
    and body, replayed to a retry until `expires_at`."""

    __tablename__ = "idempotency_keys"
    __table_args__ = (UniqueConstraint("key_id", "idempotency_key", name="uq_idempotency_keys_key"),)

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    key_id: Mapped[int] = mapped_column(RowIdType, ForeignKey("api_keys.id", ondelete="CASCADE"))
    idempotency_key: Mapped[str] = mapped_column(String(255))
    fingerprint: Mapped[str] = mapped_column(String(64))
    # in_flight: the first request runs (until `locked_until`; later it is taken as abandoned); done.
    state: Mapped[str] = mapped_column(String(16))
    status: Mapped[int | None] = mapped_column(Integer, nullable=True)
    headers: Mapped[dict[str, str] | None] = mapped_column(JSON, nullable=True)
    body: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    locked_until: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    expires_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), index=True)


class RecalibrationRecord(Base):
    """One recalibration of the threshold from the gallery's own impostor scores
    (`indexer.serving.recalibration`): ``queued`` → ``running`` → ``done`` | ``failed``, worked
    by the process holding its lease (as enrollment jobs'). ``active`` is 1 while queued or
    running, NULL after: unique, so one is active at a time per database. ``done`` of ``sample``
    photos scored; ``result`` the calibration record it wrote (migration 0012)."""

    __tablename__ = "recalibrations"
    __table_args__ = (UniqueConstraint("active", name="uq_recalibrations_active"), NEVER_REUSED)

    id: Mapped[int] = mapped_column(RowIdType, primary_key=True)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    active: Mapped[int | None] = mapped_column(Integer, nullable=True, default=1)
    trigger: Mapped[str] = mapped_column(String(200))
    sample: Mapped[int] = mapped_column(Integer)
    done: Mapped[int] = mapped_column(Integer, default=0)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    lease_owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_until: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    created: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    started: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class Setting(Base):
    __tablename__ = "settings"

    key: Mapped[str] = mapped_column(String(200), primary_key=True)
    value: Mapped[str] = mapped_column(Text)
    updated: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, onupdate=utcnow)
