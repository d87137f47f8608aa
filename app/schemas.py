"""Request and response bodies of the API (they become the OpenAPI schemas at /docs)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field


def _as_utc(value: datetime) -> datetime:
    """Times are stored in UTC; SQLite hands them back without a zone, so say it is UTC."""
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


UtcDateTime = Annotated[datetime, AfterValidator(_as_utc)]

# Row ids are 64-bit signed integers in the database (SQLite INTEGER, PostgreSQL BIGINT): a larger
# id is a 422, never an overflow inside the query.
MAX_ROW_ID = 2**63 - 1
RowId = Annotated[int, Field(ge=1, le=MAX_ROW_ID)]


class TreeCreate(BaseModel):
    """A new tree. `external_ref` is your own id for it (unique), e.g. a tag number or `EL-tree-5`."""

    model_config = ConfigDict(extra="forbid")

    external_ref: str = Field(min_length=1, max_length=200, examples=["EL-tree-5"])
    species: str | None = Field(None, max_length=200, examples=["Ulmus americana"])
    latitude: float | None = Field(None, ge=-90, le=90, description="WGS84 degrees")
    longitude: float | None = Field(None, ge=-180, le=180, description="WGS84 degrees")
    metadata: dict[str, Any] = Field(default_factory=dict, description="Free JSON kept with the tree")


class ImageOut(BaseModel):
    id: int
    surface_id: int
    sha256: str
    file_name: str | None
    width: int
    height: int
    bytes: int
    created: UtcDateTime


class ImageDetail(ImageOut):
    tree_id: int
    external_ref: str
    surface_label: str
    signatures: list[dict[str, Any]] = Field(
        description="Descriptor model, vocabulary and keypoint count per signature"
    )


class SurfaceOut(BaseModel):
    id: int
    tree_id: int
    label: str
    created: UtcDateTime
    image_count: int


class SurfaceDetail(SurfaceOut):
    external_ref: str
    images: list[ImageOut]


class TreeOut(BaseModel):
    id: int
    external_ref: str
    species: str | None
    latitude: float | None
    longitude: float | None
    metadata: dict[str, Any]
    created: UtcDateTime
    surface_count: int
    image_count: int


class TreeDetail(TreeOut):
    surfaces: list[SurfaceOut]


class TreeList(BaseModel):
    total: int
    trees: list[TreeOut]


class SurfaceCreated(SurfaceDetail):
    """The new surface with its enrolled photos (all or none were enrolled)."""


class ImagesAdded(BaseModel):
    surface_id: int
    images: list[ImageOut]


class Deleted(BaseModel):
    deleted: str = Field(examples=["tree 3"])
    images_removed: int


class Match(BaseModel):
    query: list[float] = Field(description="(x, y) in the query photo, pixels")
    image: list[float] = Field(description="(x, y) in the enrolled photo, pixels")


class CandidateOut(BaseModel):
    rank: int
    tree_id: int
    external_ref: str
    surface_id: int
    surface_label: str
    image_id: int
    score: int = Field(description="GV score: verified matches with the best image of this tree")
    bow_similarity: float
    verified_matches: int
    matches: list[Match]


class Timings(BaseModel):
    signature: float = Field(description="decode + keypoints + descriptors + BoW, ms")
    prefilter: float = Field(description="geographic filter + FAISS BoW search, ms")
    rerank: float = Field(description="loading candidates + geometric verification + per-tree aggregation, ms")
    total: float


class IdentifyResponse(BaseModel):
    novel: bool = Field(description="True when the best tree's score is below the threshold: an unknown surface")
    threshold: float
    threshold_source: str = Field(description="setting | calibrated | default")
    descriptor_model: str
    candidates: list[CandidateOut]
    searched: int = Field(description="BoW candidates verified")
    admissible_images: int | None = Field(description="Images within the radius (null without lat/lon)")
    query: dict[str, int]
    timings_ms: Timings
    stages_ms: dict[str, float] = Field(description="Finer stage times from the indexer")


class EnrollmentItemOut(BaseModel):
    id: int
    file_name: str
    status: str
    error: str | None
    tree_ref: str | None
    surface_label: str | None
    surface_id: int | None
    image_id: int | None


class EnrollmentJobOut(BaseModel):
    id: int
    status: str = Field(description="queued | running | done | failed")
    total: int
    done: int
    failed: int
    pending: int
    progress: float = Field(description="Processed items / total, 0..1")
    error: str | None = Field(description="Why the job failed as a whole (per-file errors are in items)")
    created: UtcDateTime
    updated: UtcDateTime
    items: list[EnrollmentItemOut] | None = None


class Health(BaseModel):
    status: str


class Readiness(BaseModel):
    ready: bool
    checks: dict[str, bool]
    reasons: list[str]
    status: dict[str, Any] | None = None
