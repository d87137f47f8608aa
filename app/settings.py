"""Service settings: one `Settings` object, read from flags, `BARKID_*` environment variables or defaults.

Everything the HTTP layer can be configured with lives here so that `create_app(settings)` is the
only entry point; tests build a `Settings` for a temporary data directory and a free port.
"""

from __future__ import annotations

import inspect
import os
import re
from pathlib import Path
from typing import Literal

from pydantic import Field, computed_field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError
from starlette.requests import Request

from indexer import MAX_IMAGE_PIXELS
from indexer.serving.defaults import (
    COMPANION_KEYPOINTS,
    COMPANION_SHORTLIST,
    COMPANION_THREAD,
    DEFAULT_CANDIDATES,
    DEFAULT_RADIUS_KM,
    DEFAULT_TOP_K,
    GV_ALPHA,
    GV_RHO,
    GV_SIMILARITY_TOLERANCE,
    GV_THREADS,
    PREFILTER,
    QUERY_MAX_SIDE,
    VOTES_REBUILD_SERVED,
)
from indexer.serving.query_photos import MAX_QUERY_PHOTOS
from indexer.serving.query_scale import parse_factors, parse_tilts
from indexer.store.database import default_database_url

MEGABYTE = 1024 * 1024
# A browser origin (RFC 6454): scheme, host (a name, IPv4 or [IPv6]) and an optional port.
ORIGIN = re.compile(r"https?://([A-Za-z0-9-]+(\.[A-Za-z0-9-]+)*|\[[0-9A-Fa-f:.]+\])(:[0-9]{1,5})?")
PUBLIC_URL = re.compile(r"https?://([A-Za-z0-9-]+(\.[A-Za-z0-9-]+)*|\[[0-9A-Fa-f:.]+\])(:[0-9]{1,5})?(/\S*)?")
# Files Starlette's multipart parser takes in one request (`Request.form(max_files=...)`).
MAX_FORM_FILES: int = inspect.signature(Request.form).parameters["max_files"].default

Descriptor = Literal["auto", "sift", "rootsift", "sift-chroma", "deepbark", "squeezebark", "sift+deepbark", "sift+squeezebark"]
Precision = Literal["int8", "fp32"]


class Settings(BaseSettings):
    """Configuration of one barkid service (environment prefix `BARKID_`, e.g. `BARKID_DATA_DIR`)."""

    model_config = SettingsConfigDict(env_prefix="BARKID_", extra="ignore", frozen=True)

    @field_validator("similarity_tolerance", "companion_keypoints", "companion_shortlist", mode="before")
    @classmethod
    def _check_off(cls, value: object) -> object:
        """BARKID_SIMILARITY_TOLERANCE=off (or none, null) turns the similarity check off; the
        companion limits the same (off: all keypoints, every candidate)."""
        if isinstance(value, str) and value.strip().lower() in ("off", "none", "null"):
            return None
        return value

    @field_validator("query_rescale")
    @classmethod
    def _check_rescale(cls, value: str) -> str:
        """BARKID_QUERY_RESCALE: off, or factors `query_scale.parse_factors` takes."""
        parse_factors(value)
        return value

    @field_validator("query_tilts")
    @classmethod
    def _check_tilts(cls, value: str) -> str:
        """BARKID_QUERY_TILTS: off, or tilts `query_scale.parse_tilts` takes."""
        parse_tilts(value)
        return value

    data_dir: Path = Field(Path("data"), description="Directory for the database, the FAISS index and uploads.")
    database_url: str | None = Field(
        None, description="SQLAlchemy URL; default sqlite:///<data_dir>/barkid.sqlite (WAL). PostgreSQL works too."
    )
    descriptor: Descriptor = Field(
        "auto", description="Descriptor backend; 'auto' = a learned descriptor (or a fusion) only when it leads "
        "SIFT on standard light, harsh light and a held-out bark family, else SIFT (models/weights/MODEL_CARD.md; "
        "/readyz names the choice). A fusion 'sift+deepbark' stores and verifies both descriptors of SIFT's "
        "keypoints and scores by the sum of both GV counts (docs/decisions/served-fusion.md). 'sift-chroma': SIFT of "
        "the photo's red chromaticity, which cast shadows leave alone (colour photos only; "
        "docs/decisions/chromaticity-channel.md)."
    )
    precision: Precision = Field("int8", description="Precision of the ONNX descriptor model.")
    weights_dir: Path | None = Field(
        None, description="Folder of the learned descriptors' ONNX weights and their selection.json (what "
        "`barkid export` and `barkid select` write); default: the shipped models/weights. `auto` reads the "
        "selection record of this folder."
    )
    candidates: int = Field(
        DEFAULT_CANDIDATES, ge=1, le=10_000, description="BoW candidates handed to geometric verification."
    )
    query_max_side: int | None = Field(
        QUERY_MAX_SIDE, ge=64, description="Longest side (px) a query photo is detected at; enrolled photos keep "
        "the signature's working size (1600). Smaller is faster and finds a little less "
        "(docs/decisions/query-working-size.md); null: the signature's own. A calibrated threshold applies "
        "only to the query working size it was calibrated with."
    )
    top_k: int = Field(
        DEFAULT_TOP_K, ge=1, le=100, description="Trees returned by /v1/identify unless the query says otherwise."
    )
    radius_km: float = Field(
        DEFAULT_RADIUS_KM, gt=0, description="With lat/lon, trees farther than this are not searched."
    )
    threshold: float | None = Field(
        None, description="Novel-surface GV-score threshold; overrides the calibrated one when set."
    )
    identification_retention_days: float = Field(
        30, ge=0, le=3650, description="Days an identification's query photo is kept, so its matches can be "
        "drawn (GET /v1/identifications/{id}/matches/{image_id}.png); 0: photos are not kept."
    )
    gv_alpha: int = Field(
        GV_ALPHA, ge=1, le=100, description="Geometric verification: spatial neighbours α (default chosen on "
        "validation surfaces; docs/eval/detector_contrast_and_gv.md)."
    )
    gv_rho: float = Field(
        GV_RHO, gt=0, le=1, description="Geometric verification: share ρ of the α neighbours that must agree. "
        "A calibrated threshold applies only to the α and ρ it was calibrated with."
    )
    similarity_tolerance: float | None = Field(
        GV_SIMILARITY_TOLERANCE, gt=0, le=0.5, description="After GV, a photo scores the matches one similarity "
        "transform explains within this fraction of its keypoints' extent (docs/decisions/similarity-check.md); "
        "off: GV's count alone. A calibrated threshold applies only to the tolerance it was calibrated with."
    )
    prefilter: Literal["votes", "raw-votes", "bow"] = Field(
        PREFILTER, description="Which enrolled photos GV sees: votes (every query descriptor's nearest enrolled "
        "descriptors vote for their photos; holds under another light among thousands of look-alike photos; "
        "SIFT's descriptors vote in RootSIFT's space), raw-votes (the same over the descriptors as stored) or "
        "bow (the bag-of-words search; docs/decisions/registry-prefilter.md). A calibrated threshold applies "
        "only to the pre-filter it was calibrated with."
    )
    votes_rebuild: Literal["background", "blocking"] = Field(
        VOTES_REBUILD_SERVED, description="A vote index file that wants a rebuild (lost, damaged, another vote "
        "space, an older rule's lists): built on a thread while the service answers (background: the older "
        "file's lists serve meanwhile, or the bag of words where there is none; /readyz's status.votes says "
        "which, and the build's progress) or before the first answer (blocking). Of the processes sharing a "
        "data dir one builds; the others take its file when it is saved (docs/decisions/registry-prefilter.md)."
    )
    companion_keypoints: int | None = Field(
        COMPANION_KEYPOINTS, ge=1, le=100_000, description="A fusion's companion (sift+deepbark) describes only "
        "the query's strongest this many keypoints; unset: all of them (docs/decisions/companion-cost.md). A "
        "calibrated threshold applies only to the companion limits it was calibrated with."
    )
    companion_shortlist: int | None = Field(
        COMPANION_SHORTLIST, ge=1, le=10_000, description="A fusion's companion verifies only the candidates "
        "SIFT's geometric verification verified best, this many; unset: every candidate. A calibrated threshold "
        "applies only to the companion limits it was calibrated with."
    )
    companion_thread: bool = Field(
        COMPANION_THREAD, description="A fusion's companion describes the query on a thread of its own while "
        "SIFT's pre-filter and geometric verification run (the same scores, sooner on a free core)."
    )
    gv_threads: int = Field(
        GV_THREADS, ge=1, le=64, description="Threads one identification's geometric verification runs its "
        "candidate groups on (one BLAS thread each; docs/decisions/blas-threads.md)."
    )
    max_upload_bytes: int = Field(20 * MEGABYTE, ge=1, description="Largest photo accepted (bytes).")
    max_pixels: int = Field(
        MAX_IMAGE_PIXELS, ge=1, le=MAX_IMAGE_PIXELS, description="Largest photo accepted (pixels; at most 40 MP)."
    )
    max_photos_per_request: int = Field(24, ge=1, description="Photos in one surface / image upload.")
    check_model: Literal["similarity", "affine", "homography"] = Field(
        "similarity", description="The transform the similarity check after GV fits to a photo's matches: "
        "similarity (the default), affine or homography (measured on oblique field photos: "
        "docs/eval/field_photos.md). A calibrated threshold applies only to the model it was calibrated with."
    )
    query_rescale: str = Field(
        "off", description="When a query is answered novel, search its photos once more detected at these "
        "multiples of the first pass's scale (comma-separated, each in [0.25, 2], e.g. '0.5,2': a photo taken "
        "nearer or farther than the enrolled ones; docs/decisions/query-scale.md); off: one pass only."
    )
    query_tilts: str = Field(
        "off", description="In that second look, also detect each photo through tilted views: for each t "
        "(comma-separated, each in (1, 2]), stretched by √t along its width and shrunk by √t along its height, "
        "and the other way round, for bark photographed turned by arccos(1/t) (e.g. '1.22,1.56': 35° and 50°; "
        "docs/decisions/query-scale.md); off: none."
    )
    photo_checks: bool = Field(
        True, description="Refuse a query photo that cannot be identified (too blurred, dark, bright, too few "
        "keypoints, too little bark) before it is searched, with the advice to retake it "
        "(docs/decisions/photo-checks.md)."
    )
    max_bulk_bytes: int = Field(512 * MEGABYTE, ge=1, description="Largest bulk enrollment request (bytes).")
    max_bulk_files: int = Field(2000, ge=1, description="Photos in one bulk enrollment (files or zip members).")
    max_zip_bytes: int = Field(1024 * MEGABYTE, ge=1, description="Largest bulk zip content, all entries "
                               "uncompressed (bytes); it is checked before anything is unpacked.")
    max_zip_entries: int = Field(10_000, ge=1, description="Entries in one bulk zip (photos, folders and "
                                 "skipped files alike).")
    demo_if_empty: bool = Field(False, description="Enroll a small synthetic demo forest when the database is empty.")
    demo_trees: int = Field(4, ge=1, le=50, description="Trees in the demo forest (2 surfaces each).")
    public_url: str = Field("http://127.0.0.1:8000", description="Base URL the service is reached at (printed curl).")
    job_poll_seconds: float = Field(0.5, gt=0, description="How often the enrollment worker looks for queued jobs.")
    job_lease_seconds: float = Field(
        30.0, ge=1, le=3600,
        description="How long the lease of a bulk job or a model upgrade lasts unrenewed: a process that dies "
                    "with one lets another take it over this long after its last heartbeat (renewed every third of it).",
    )
    recalibration: Literal["raise", "replace", "off"] = Field(
        "raise", description="The threshold recalibrated from the gallery's own impostor scores once a bulk job "
        "leaves the calibration stale (and on POST /v1/admin/recalibrate): raise (the default) moves the threshold "
        "and tree margin only upward from the validation-set calibration of `barkid calibrate`; replace serves "
        "the gallery's own fit; off never recalibrates after a bulk job (docs/decisions/gallery-recalibration.md)."
    )
    recalibration_sample: int = Field(
        200, ge=10, le=5000, description="Enrolled photos (one per tree) a recalibration queries as impostors."
    )
    signature_slots: int = Field(
        default_factory=lambda: os.cpu_count() or 1, ge=1,
        description="Identify and enrollment requests computing signatures at once (default: the number of cores).",
    )
    signature_queue: int = Field(
        2, ge=0, description="Requests that wait for a signature slot; beyond them the answer is 503 with Retry-After."
    )
    busy_retry_after_s: int = Field(1, ge=1, description="The Retry-After (seconds) of that 503.")
    idempotency_ttl_s: int = Field(
        24 * 3600, ge=24 * 3600, description="How long the answer of a POST sent with an Idempotency-Key is kept "
        "for its retries (seconds; at least 24 h)."
    )
    idempotency_lease_s: int = Field(
        600, ge=1, description="How long an unanswered first request blocks its Idempotency-Key (409 to a retry); "
        "after it the key is taken as abandoned (its process died) and a retry is carried out."
    )
    orphan_grace_s: float = Field(
        3600, ge=0, le=7 * 24 * 3600,
        description="Age (seconds) an upload folder no job names, or a photo file no row references, must reach "
                    "before it is removed: younger ones may be another process's write in progress, and are swept "
                    "by a later start or the hourly housekeeping (0: at once, for a single process).",
    )
    keep_failed_photos_hours: float = Field(
        168, ge=0, description="How long the photos of failed or cancelled bulk items are kept for a retry "
        "(POST /v1/enrollments/{id}/retry) after their job ended."
    )
    callback_attempts: int = Field(4, ge=1, le=20, description="Tries of a bulk job's end-of-job callback POST.")
    callback_backoff_s: float = Field(
        2.0, gt=0, le=3600, description="Wait before the second callback try; doubled before each further one."
    )
    callback_timeout_s: float = Field(5.0, gt=0, le=120, description="Timeout of one callback POST (seconds).")
    cors_origins: str = Field(
        "", description="Comma-separated origins a browser may call the API from (e.g. "
        "`https://field.example.org`); `*` for any; empty: no CORS headers."
    )
    max_header_bytes: int = Field(
        32 * 1024, ge=1024, le=MEGABYTE, description="Largest request line and headers together (bytes); more is "
        "431 request-headers-too-large."
    )
    max_header_count: int = Field(100, ge=10, le=10_000, description="Most header fields in one request; more is 431.")
    header_timeout_s: float = Field(
        10.0, gt=0, le=600, description="Time a client has to send its request line and headers, from connecting "
        "or from the previous answer (seconds); then 408 request-timeout and the connection is closed."
    )
    body_timeout_s: float = Field(
        30.0, gt=0, le=3600, description="Longest wait for the next part of a request body (seconds); then 408."
    )
    min_body_rate: float = Field(
        1024, gt=0, description="Least average rate of a request body after its first body_timeout_s "
        "(bytes/s); slower is 408, so a body sent a byte at a time holds no worker for long."
    )
    log_format: Literal["text", "json"] = Field(
        "text", description="Log lines as text, or one JSON object per line (for log collectors)."
    )

    @field_validator("cors_origins")
    @classmethod
    def _check_origins(cls, value: str) -> str:
        """Each entry is `*` or an origin, scheme://host[:port] with no path: anything else (a
        JSON list, a URL with a path) would silently match no browser."""
        for origin in (part.strip() for part in value.split(",")):
            if origin and origin != "*" and not ORIGIN.fullmatch(origin):
                raise ValueError(f"{origin!r} is not an origin: give comma-separated origins such as "
                                 "https://field.example.org or http://127.0.0.1:8080 (scheme://host[:port], no "
                                 "path, no quotes or brackets), or *")
        return value

    @field_validator("public_url")
    @classmethod
    def _check_public_url(cls, value: str) -> str:
        if not PUBLIC_URL.fullmatch(value):
            raise ValueError(f"{value!r} is not an http(s) URL such as https://barkid.example.org")
        return value

    @field_validator("database_url")
    @classmethod
    def _check_database_url(cls, value: str | None) -> str | None:
        if value is None:
            return None
        try:
            backend = make_url(value).get_backend_name()
        except (ArgumentError, ValueError):
            raise ValueError("not a database URL (e.g. postgresql+psycopg://user@host/barkid or "
                             "sqlite:///data/barkid.sqlite)") from None
        if backend not in ("sqlite", "postgresql"):
            raise ValueError(f"the database is SQLite or PostgreSQL, not {backend!r}")
        return value

    @model_validator(mode="after")
    def _check_limits(self) -> Settings:
        """Limits that contradict each other are refused at start-up, not met by the first request."""
        if self.max_upload_bytes > self.max_bulk_bytes:
            raise ValueError("max_upload_bytes is larger than max_bulk_bytes: no bulk job could hold such a photo")
        if self.max_photos_per_request > MAX_FORM_FILES:
            raise ValueError(f"max_photos_per_request is over {MAX_FORM_FILES}, the files one form may hold")
        if self.idempotency_lease_s >= self.idempotency_ttl_s:
            raise ValueError("idempotency_lease_s must be shorter than idempotency_ttl_s")
        return self

    @computed_field  # type: ignore[prop-decorator]
    @property
    def resolved_database_url(self) -> str:
        """The database URL in use: the setting, or the SQLite file under the data directory."""
        return self.database_url or default_database_url(self.data_dir)

    @property
    def cors_origin_list(self) -> list[str]:
        """`cors_origins` split at commas, blanks dropped."""
        return [origin.strip() for origin in self.cors_origins.split(",") if origin.strip()]

    @property
    def uploads_dir(self) -> Path:
        """Where bulk-enrollment photos are stored before the 202 (one folder per job)."""
        return self.data_dir / "uploads"

    @property
    def max_request_bytes(self) -> int:
        """Largest multipart body for a several-photo upload (the photos plus form overhead)."""
        return self.max_upload_bytes * self.max_photos_per_request + MEGABYTE

    @property
    def max_identify_request_bytes(self) -> int:
        """Largest multipart body of an identification: its photos (`MAX_QUERY_PHOTOS`) plus form overhead."""
        return self.max_upload_bytes * MAX_QUERY_PHOTOS + 64 * 1024
