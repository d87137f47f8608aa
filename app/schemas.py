"""Request and response bodies of the API (they become the OpenAPI schemas at /docs)."""

from __future__ import annotations

import re
from datetime import UTC, datetime
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, WithJsonSchema, model_validator

from app.stored_text import json_problem


def _as_utc(value: datetime) -> datetime:
    """Times are stored in UTC; SQLite hands them back without a zone, so say it is UTC."""
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


UtcDateTime = Annotated[datetime, AfterValidator(_as_utc)]

# Row ids are 64-bit signed integers in the database (SQLite INTEGER, PostgreSQL BIGINT): a larger
# id is a 422, never an overflow inside the query.
MAX_ROW_ID = 2**63 - 1
# Names and labels may hold any character but NUL, which PostgreSQL's text cannot store: it is a
# 422 on every database engine (SQLite, PostgreSQL), never a database error.
NO_NUL = r"^[^\x00]*$"
_DECIMAL = re.compile(r"[0-9]{1,19}")
# ISO 8601 / RFC 3339 dates and times, as the schema's `format: date-time` says: not a number
# (pydantic would read `0.5` as seconds since 1970).
_ISO_DATE = re.compile(r"[0-9]{4}-[0-9]{2}-[0-9]{2}([T ][0-9]{2}:[0-9]{2}(:[0-9]{2}(\.[0-9]+)?)?"
                       r"(Z|[+-][0-9]{2}:?[0-9]{2})?)?", re.IGNORECASE)


def _plain_integer(value: object) -> object:
    """An id sent as text is ASCII digits alone (`" 1"`, `"1 "`, `"+1"`, `"1_0"` are not ids)."""
    if isinstance(value, str) and not _DECIMAL.fullmatch(value):
        raise ValueError("an id is a decimal integer of ASCII digits, nothing around them")
    return value


def _iso_date_time(value: object) -> object:
    if isinstance(value, str) and not _ISO_DATE.fullmatch(value):
        raise ValueError("a date is ISO 8601, e.g. 2026-05-04 or 2026-05-04T09:30:00Z")
    return value


RowId = Annotated[int, Field(ge=1, le=MAX_ROW_ID), BeforeValidator(_plain_integer)]
IsoDateTime = Annotated[datetime, BeforeValidator(_iso_date_time)]


def _storable_metadata(value: dict[str, Any] | None) -> dict[str, Any] | None:
    """Free JSON both engines store and every answer echoes unchanged (`app.stored_text`)."""
    why = None if value is None else json_problem(value, "metadata")
    if why is not None:
        raise ValueError(why)
    return value


Metadata = Annotated[dict[str, Any], AfterValidator(_storable_metadata)]


# Latitude and longitude come together or not at all; null is accepted as "not given", and the
# schema lists them as plain numbers so that it can say the pairing (`dependentRequired`).
Latitude = Annotated[Annotated[float, Field(ge=-90, le=90)] | None,
                     WithJsonSchema({"type": "number", "minimum": -90, "maximum": 90})]
Longitude = Annotated[Annotated[float, Field(ge=-180, le=180)] | None,
                      WithJsonSchema({"type": "number", "minimum": -180, "maximum": 180})]


class TreeCreate(BaseModel):
    """A new tree. `external_ref` is your own id for it (unique), e.g. a tag number or `EL-tree-5`."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "dependentRequired": {"latitude": ["longitude"], "longitude": ["latitude"]},
        "examples": [{"external_ref": "EL-tree-5", "species": "Ulmus americana", "latitude": 46.8,
                      "longitude": -71.22, "metadata": {"planted": 1998}}],
    })

    external_ref: str = Field(min_length=1, max_length=200, pattern=NO_NUL, examples=["EL-tree-5"])
    species: str | None = Field(None, max_length=200, pattern=NO_NUL, examples=["Ulmus americana"])
    latitude: Latitude = Field(None, description="WGS84 degrees (with longitude)")
    longitude: Longitude = Field(None, description="WGS84 degrees (with latitude)")
    metadata: Metadata = Field(default_factory=dict, description="Free JSON kept with the tree (no NUL, no lone "
                               "surrogate, finite numbers, nested at most 32 deep)")

    @model_validator(mode="after")
    def _both_or_neither(self) -> TreeCreate:
        if (self.latitude is None) != (self.longitude is None):
            raise ValueError("give both latitude and longitude, or neither")
        return self


class TreePatch(BaseModel):
    """A JSON merge patch (RFC 7396) of a tree's editable fields: a member sent replaces the field,
    `null` clears it (species, the location, a metadata member), a member left out keeps it;
    `metadata` is merged member by member. The location changes as a pair: send both latitude and
    longitude (numbers, or both null to clear it)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "dependentRequired": {"latitude": ["longitude"], "longitude": ["latitude"]},
        "anyOf": [{"properties": {"latitude": {"type": "number"}, "longitude": {"type": "number"}}},
                  {"properties": {"latitude": {"type": "null"}, "longitude": {"type": "null"}}}],
        "examples": [{"species": "Ulmus rubra", "metadata": {"planted": None, "girth_cm": 212}}],
    })

    external_ref: str = Field(None, min_length=1, max_length=200, pattern=NO_NUL, examples=["EL-tree-5"])
    species: str | None = Field(None, max_length=200, pattern=NO_NUL)
    latitude: Annotated[float, Field(ge=-90, le=90)] | None = Field(None, description="WGS84 degrees (with longitude)")
    longitude: Annotated[float, Field(ge=-180, le=180)] | None = Field(None,
                                                                      description="WGS84 degrees (with latitude)")
    metadata: Metadata | None = Field(None, description="Merged into the tree's metadata; null clears it")

    @model_validator(mode="after")
    def _location_as_a_pair(self) -> TreePatch:
        sent = {"latitude", "longitude"} & self.model_fields_set
        if len(sent) == 1 or (sent and (self.latitude is None) != (self.longitude is None)):
            raise ValueError("send latitude and longitude together: both numbers, or both null")
        if "external_ref" in self.model_fields_set and self.external_ref is None:
            raise ValueError("external_ref cannot be null")
        return self

    def merge_patch(self) -> dict[str, Any]:
        """The members sent, as they were sent (null included)."""
        return {name: getattr(self, name) for name in self.model_fields_set}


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
    updated_at: UtcDateTime = Field(description="When the tree's own fields last changed (its creation at first)")
    version: int = Field(description="Counts the edits of the tree's fields; the ETag names it")
    surface_count: int
    image_count: int


class TreeDetail(TreeOut):
    surfaces: list[SurfaceOut]


class TreeList(BaseModel):
    total: int = Field(description="Trees matching the filters, on every page")
    trees: list[TreeOut]
    next_cursor: str | None = Field(None, description="Send as `cursor` for the next page (null: the last page)")


class ImageList(BaseModel):
    surface_id: int
    images: list[ImageOut]
    next_cursor: str | None = Field(None, description="Send as `cursor` for the next page (null: the last page)")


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
    score: float = Field(description="The tree's score, what the threshold and the tree margin compare: the mean "
                         "image score of its best surface's best two photos (a surface with one photo: that "
                         "photo's image score)")
    image_score: int = Field(description="GV score of `image_id`, this tree's best photo: its verified matches (a "
                             "fusion such as sift+deepbark: SIFT's plus the learned descriptor's, a pair both "
                             "verify counted twice)")
    bow_similarity: float
    verified_matches: int = Field(description="Distinct verified keypoint pairs with `image_id`, the length "
                                  "of `matches` (= image_score, except for a fusion)")
    query_photo: int = Field(0, description="Which photo of the request `matches` lie in (0-based; 0 for one photo)")
    matches: list[Match]


class Timings(BaseModel):
    signature: float = Field(description="decode + keypoints + descriptors + BoW, ms")
    prefilter: float = Field(description="geographic filter + FAISS BoW search, ms")
    rerank: float = Field(description="loading candidates + geometric verification + per-tree aggregation, ms")
    total: float


class IdentifyResponse(BaseModel):
    identification_id: int | None = Field(None, description="The kept identification "
                                          "(GET /v1/identifications/{id}; its match drawings while the photo is kept)")
    novel: bool = Field(description="True when the best tree's score is below the threshold: an unknown surface")
    ambiguous: bool = Field(False, description="Not novel, but the second-best tree is less than `min_margin` behind "
                            "the best: no single tree is the answer; `candidates` lists both")
    margin: float | None = Field(None, description="Best tree's score minus the second-best other tree's "
                                 "(null without candidates)")
    min_margin: float | None = Field(None, description="Least margin that names one tree (calibrated or default)")
    threshold: float
    threshold_source: str = Field(description="setting | calibrated | default")
    descriptor_model: str
    candidates: list[CandidateOut]
    searched: int = Field(description="BoW candidates verified")
    admissible_images: int | None = Field(description="Images within the radius (null without lat/lon)")
    query: dict[str, int] = Field(description="The first photo's keypoints, width and height")
    photos: list[dict[str, float]] = Field(description="Each photo in request order: its keypoints, width, height "
                                           "and what the photo checks measured (sharpness, brightness, clipped, "
                                           "coverage: docs/decisions/photo-checks.md)")
    timings_ms: Timings
    stages_ms: dict[str, float] = Field(description="Finer stage times from the indexer")


class EnrollmentItemOut(BaseModel):
    id: int
    file_name: str
    status: str = Field(description="queued | done | failed | cancelled")
    error: str | None
    tree_ref: str | None
    surface_label: str | None
    surface_id: int | None
    image_id: int | None


class CallbackDelivery(BaseModel):
    """The delivery record of a job's end-of-job callback."""

    state: str = Field(description="pending (not tried yet, or to be tried again) | delivered | failed (gave up)")
    attempts: int = Field(description="POSTs tried so far")
    last_status: int | None = Field(description="HTTP status of the last try (null: no answer)")
    last_error: str | None = Field(description="Why the last try did not count as delivered")
    delivered_at: UtcDateTime | None = Field(description="When a 2xx answered it")


class EnrollmentJobOut(BaseModel):
    id: int
    status: str = Field(description="queued | running | done | failed | cancelled")
    total: int
    done: int
    failed: int
    cancelled: int = Field(0, description="Items not enrolled because the job was cancelled")
    pending: int
    progress: float = Field(description="Processed items (done, failed or cancelled) / total, 0..1")
    error: str | None = Field(description="Why the job failed as a whole (per-file errors are in items)")
    created: UtcDateTime
    updated: UtcDateTime
    retry_of: int | None = Field(None, description="The job whose failed and cancelled items this one retries")
    callback_url: str | None = Field(None, description="POSTed this job's summary when it ended")
    callback: CallbackDelivery | None = Field(None, description="The callback's delivery record")
    items: list[EnrollmentItemOut] | None = None


class EnrollmentJobList(BaseModel):
    """One page of bulk jobs, newest first; `next_cursor` (also the `Link: rel="next"` header) is
    null on the last page."""

    jobs: list[EnrollmentJobOut]
    next_cursor: str | None


class EnrollmentItemList(BaseModel):
    """One page of a job's items in upload order; `next_cursor` is null on the last page."""

    job_id: int
    items: list[EnrollmentItemOut]
    next_cursor: str | None


class Health(BaseModel):
    status: str


class Readiness(BaseModel):
    ready: bool
    checks: dict[str, bool]
    reasons: list[str]
    status: dict[str, Any] | None = None


# ---------------------------------------------------------------------------------------- examples
# One example per model, shown in the OpenAPI document (`examples`) and used by clients' generators.
_CREATED = "2026-05-04T09:30:00Z"
_IMAGE = {"id": 17, "surface_id": 3, "sha256": "9f2c" + "0" * 60, "file_name": "EL-tree-5_frame-1_left_1.jpg",
          "width": 1600, "height": 1200, "bytes": 412_345, "created": _CREATED}
_SURFACE = {"id": 3, "tree_id": 5, "label": "EL-tree-5_frame-1", "created": _CREATED, "image_count": 1}
_TREE = {"id": 5, "external_ref": "EL-tree-5", "species": "Ulmus americana", "latitude": 46.8, "longitude": -71.22,
         "metadata": {"planted": 1998}, "created": _CREATED, "updated_at": _CREATED, "version": 1,
         "surface_count": 1, "image_count": 1}
_MATCH = {"query": [812.5, 430.0], "image": [790.25, 455.5]}
_CANDIDATE = {"rank": 1, "tree_id": 5, "external_ref": "EL-tree-5", "surface_id": 3,
              "surface_label": "EL-tree-5_frame-1", "image_id": 17, "score": 81.5, "image_score": 84,
              "bow_similarity": 0.41,
              "verified_matches": 84, "query_photo": 0, "matches": [_MATCH]}
_TIMINGS = {"signature": 310.2, "prefilter": 1.8, "rerank": 95.4, "total": 407.4}
_ITEM = {"id": 1, "file_name": "EL-tree-5_frame-2/left_1.jpg", "status": "done", "error": None,
         "tree_ref": "EL-tree-5", "surface_label": "EL-tree-5_frame-2", "surface_id": 4, "image_id": 18}
_JOB = {"id": 2, "status": "running", "total": 12, "done": 5, "failed": 1, "cancelled": 0, "pending": 6,
        "progress": 0.5, "error": None, "created": _CREATED, "updated": _CREATED, "retry_of": None,
        "callback_url": None, "callback": None}
EXAMPLES: dict[type[BaseModel], dict[str, Any]] = {
    ImageOut: _IMAGE,
    ImageDetail: {**_IMAGE, "tree_id": 5, "external_ref": "EL-tree-5", "surface_label": "EL-tree-5_frame-1",
                  "signatures": [{"descriptor_model": "sift:opencv-5.1.0", "vocabulary_version": 1,
                                  "keypoints": 500},
                                 {"descriptor_model": "deepbark-int8:7176c71359a6", "vocabulary_version": None,
                                  "keypoints": 500}]},
    SurfaceOut: _SURFACE,
    SurfaceDetail: {**_SURFACE, "external_ref": "EL-tree-5", "images": [_IMAGE]},
    SurfaceCreated: {**_SURFACE, "external_ref": "EL-tree-5", "images": [_IMAGE]},
    TreeOut: _TREE,
    TreeDetail: {**_TREE, "surfaces": [_SURFACE]},
    TreeList: {"total": 1, "trees": [_TREE], "next_cursor": None},
    ImageList: {"surface_id": 3, "images": [_IMAGE], "next_cursor": None},
    ImagesAdded: {"surface_id": 3, "images": [_IMAGE]},
    Deleted: {"deleted": "tree 5", "images_removed": 4},
    Match: _MATCH,
    CandidateOut: _CANDIDATE,
    Timings: _TIMINGS,
    IdentifyResponse: {"novel": False, "threshold": 21.8, "threshold_source": "calibrated",
                       "descriptor_model": "sift:opencv-5.1.0+deepbark-int8:7176c71359a6", "candidates": [_CANDIDATE],
                       "searched": 200, "admissible_images": None, "query": {"keypoints": 500},
                       "photos": [{"keypoints": 500, "width": 1280, "height": 960, "sharpness": 2.91,
                                   "brightness": 0.41, "clipped": 0.002, "coverage": 0.98}],
                       "timings_ms": _TIMINGS, "stages_ms": {"decode": 20.1, "signature": 290.1, "gv": 90.2}},
    EnrollmentItemOut: _ITEM,
    EnrollmentJobOut: {**_JOB, "items": [_ITEM]},
    CallbackDelivery: {"state": "delivered", "attempts": 1, "last_status": 204, "last_error": None,
                       "delivered_at": _CREATED},
    EnrollmentJobList: {"jobs": [_JOB], "next_cursor": "eyJwIjp7ImlkIjoyfSwicyI6ImVucm9sbG1lbnRzOiJ9"},
    EnrollmentItemList: {"job_id": 2, "items": [_ITEM], "next_cursor": None},
    Health: {"status": "ok"},
    Readiness: {"ready": False, "checks": {"database": True, "model": False, "index": False, "worker": True},
                "reasons": ["model not loaded: no vocabulary for descriptor model 'sift:opencv-5.1.0'"],
                "status": None},
}
for _model, _example in EXAMPLES.items():
    _model.model_config["json_schema_extra"] = {"examples": [_example]}
    _model.model_rebuild(force=True)


SIGHTING_EXAMPLE = {"identification_id": 12, "time": "2026-12-16T20:31:00Z", "score": 120, "answer": True,
                    "ambiguous": False, "image_id": 7, "photo_kept": True}


class TreeSighting(BaseModel):
    """One kept identification in which the tree reached the threshold."""

    model_config = ConfigDict(json_schema_extra={"examples": [SIGHTING_EXAMPLE]})

    identification_id: int
    time: UtcDateTime
    score: float = Field(description="The tree's score in that identification (see the identify answer's `score`)")
    answer: bool = Field(description="The identification named this tree (ranked first, not novel, not ambiguous)")
    ambiguous: bool = Field(description="The identification was ambiguous (this tree and another were too close)")
    image_id: int = Field(description="The tree's enrolled photo that matched best")
    photo_kept: bool = Field(description="The query photo is still kept: its match drawing can be fetched")


class TreeSightingList(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{"tree_id": 1, "sightings": [SIGHTING_EXAMPLE],
                                                               "next_cursor": None}]})

    tree_id: int
    sightings: list[TreeSighting] = Field(description="Newest first; `limit` of them while there are more")
    next_cursor: str | None = Field(None, description="Send as `cursor` for the next page (null: the last page)")
