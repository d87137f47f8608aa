"""Every 4xx/5xx answer is an RFC 9457 problem document (`application/problem+json`).

`{"type": "https://barkid.dev/problems/<name>", "title": ..., "status": ..., "detail": ...,
"instance": "<request path>", ...extension members}`. Clients branch on `type` (stable), people read
`detail`. `PROBLEMS` is the one table from an error class to its (status, type, title); a class not
in it is looked up through its bases, so a subclass may take its own entry. HTTP errors raised by
the framework itself (404 for an unknown path, 405) have no class of their own and are looked up by
status in `FRAMEWORK_PROBLEMS`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import BaseRoute, Match, Route
from starlette.types import Scope

from app.request_context import REQUEST_ID_HEADER, current_request_id
from app.stored_text import printable
from indexer import MAX_IMAGE_PIXELS
from indexer.core.channels import PhotoWithoutColour
from indexer.core.imageio import ImageError, TooManyPixels, UnsupportedFormat
from indexer.serving.admission import Busy
from indexer.serving.errors import (
    AlreadyExists,
    BlurredPhoto,
    BrightPhoto,
    DarkPhoto,
    DuplicateImage,
    FewKeypoints,
    InvalidRequest,
    LittleBark,
    MissingSignature,
    NotFound,
    NotReady,
    StorageFull,
    UnusablePhoto,
    VersionMismatch,
)
from indexer.serving.model_switch import UpgradeConflict
from indexer.serving.recalibration_jobs import RecalibrationRunning

log = logging.getLogger("barkid.app")

PROBLEM_MEDIA_TYPE = "application/problem+json"
# Problem types are absolute URIs under this prefix; each is described in docs/api.md ("Problem types").
PROBLEM_BASE = "https://barkid.dev/problems/"
# The Retry-After of a 503 while no model or vocabulary is loaded (an operator has to act: not soon).
NOT_READY_RETRY_AFTER_S = 30


@dataclass(frozen=True)
class ProblemType:
    """One kind of error answer: its status, its stable `type` name and a title that never varies."""

    name: str
    status: int
    title: str

    @property
    def uri(self) -> str:
        return PROBLEM_BASE + self.name


class ApiError(Exception):
    """An error the app raises itself; its class picks the answer in `PROBLEMS`.

    `extensions` become members of the problem document (e.g. `max_bytes`), `headers` HTTP headers.
    """

    def __init__(self, detail: str, *, headers: Mapping[str, str] | None = None, **extensions: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        self.headers = dict(headers or {})
        self.extensions = extensions


class BadRequest(ApiError):
    """A request that cannot be carried out as sent (no photos, no way to tell where photos go)."""


class RepeatedPhoto(ApiError):
    """The same photo twice in one request."""


class BadArchive(ApiError):
    """A bulk zip that is unsafe or not in the Bark-Id layout."""


class PhotoTooSmall(ImageError):
    """A photo with a side under the smallest a signature can be made of."""


class PhotoTooLarge(ApiError):
    """One photo over `max_bytes`."""


class TooManyPhotos(ApiError):
    """More photos in one request than `max_photos`."""


class RequestTooLarge(StarletteHTTPException):
    """A request body over the cap of its route (`max_bytes`). An HTTPException, so that FastAPI
    passes it on unchanged when it is raised while the body is parsed."""

    def __init__(self, max_bytes: int, detail: str) -> None:
        # Connection: close makes uvicorn drop the connection instead of reading the rest of the body.
        super().__init__(413, detail, headers={"Connection": "close"})
        self.extensions = {"max_bytes": max_bytes}


class Unauthorized(ApiError):
    """No API key, or an unknown or revoked one."""


class Forbidden(ApiError):
    """A known key whose role is too low for the route."""


class UnknownResource(ApiError):
    """A tree / surface / image / job id that does not exist."""


class IdempotencyKeyReused(ApiError):
    """An `Idempotency-Key` sent again with another request (method, path, body)."""


class IdempotencyKeyInFlight(ApiError):
    """The first request with this `Idempotency-Key` has not been answered yet."""


class PreconditionFailed(ApiError):
    """An `If-Match` that names no longer the current version of the resource."""


class PreconditionRequired(ApiError):
    """A conditional write sent without `If-Match`."""


class InvalidCursor(ApiError):
    """A pagination cursor this service did not hand out (or for other filters)."""


class JobEnded(ApiError):
    """A cancel of a bulk job that has already ended (done, failed or cancelled)."""


class JobNotEnded(ApiError):
    """A retry of a bulk job that is still queued or running."""


class NothingToRetry(ApiError):
    """A retry of a bulk job without a failed or cancelled item whose photo is still kept."""


class CorsRefused(ApiError):
    """A CORS preflight from an origin, or asking for a method or headers, that is not allowed."""


class HeadersTooLarge(ApiError):
    """The request line and headers are over the server's size or count limit (`max_header_bytes`,
    `max_header_count`), answered before any route runs."""


class RequestTimedOut(ApiError):
    """The client sent its request line and headers, or the next part of its body, too slowly
    (`header_timeout_s`, `body_timeout_s`)."""


class ServiceStarting(ApiError):
    """The database is not open yet."""


class ModelNotReady(ApiError):
    """No descriptor model or vocabulary is loaded."""


PROBLEMS: dict[type[BaseException], ProblemType] = {
    RequestValidationError: ProblemType("validation-error", 422, "The request is not valid"),
    BadRequest: ProblemType("bad-request", 400, "The request cannot be carried out"),
    InvalidRequest: ProblemType("bad-request", 400, "The request cannot be carried out"),
    RepeatedPhoto: ProblemType("repeated-photo", 400, "The same photo was sent twice"),
    BadArchive: ProblemType("bad-archive", 400, "The zip cannot be enrolled"),
    ImageError: ProblemType("bad-photo", 400, "The photo cannot be read"),
    PhotoTooSmall: ProblemType("photo-too-small", 400, "The photo is too small for a signature"),
    PhotoWithoutColour: ProblemType("photo-without-colour", 422, "The photo has no colour"),
    BlurredPhoto: ProblemType("photo-blurred", 400, "The photo is too blurred to identify"),
    DarkPhoto: ProblemType("photo-too-dark", 400, "The photo is too dark to identify"),
    BrightPhoto: ProblemType("photo-too-bright", 400, "The photo is too bright to identify"),
    FewKeypoints: ProblemType("photo-too-few-keypoints", 400, "The photo shows too little texture to identify"),
    LittleBark: ProblemType("photo-too-little-bark", 400, "The photo shows too little bark to identify"),
    UnsupportedFormat: ProblemType("unsupported-media-type", 415, "The photo's format is not accepted"),
    TooManyPixels: ProblemType("photo-too-many-pixels", 413, "The photo has too many pixels"),
    PhotoTooLarge: ProblemType("photo-too-large", 413, "The photo is too large"),
    TooManyPhotos: ProblemType("too-many-photos", 413, "Too many photos in one request"),
    RequestTooLarge: ProblemType("request-too-large", 413, "The request body is too large"),
    Unauthorized: ProblemType("unauthorized", 401, "A valid API key is needed"),
    Forbidden: ProblemType("forbidden", 403, "The API key's role is too low"),
    UnknownResource: ProblemType("not-found", 404, "No such resource"),
    NotFound: ProblemType("not-found", 404, "No such resource"),
    DuplicateImage: ProblemType("duplicate-image", 409, "The photo is already enrolled"),
    AlreadyExists: ProblemType("already-exists", 409, "The name is already taken"),
    IdempotencyKeyReused: ProblemType("idempotency-key-reused", 422,
                                      "The Idempotency-Key was used for another request"),
    IdempotencyKeyInFlight: ProblemType("idempotency-key-in-flight", 409,
                                        "The first request with this Idempotency-Key is still running"),
    PreconditionFailed: ProblemType("precondition-failed", 412, "The resource changed since it was read"),
    VersionMismatch: ProblemType("precondition-failed", 412, "The resource changed since it was read"),
    PreconditionRequired: ProblemType("precondition-required", 428, "The request must be conditional"),
    InvalidCursor: ProblemType("invalid-cursor", 422, "The cursor is not valid"),
    JobEnded: ProblemType("job-ended", 409, "The job has already ended"),
    JobNotEnded: ProblemType("job-not-ended", 409, "The job has not ended yet"),
    NothingToRetry: ProblemType("nothing-to-retry", 409, "The job has nothing to retry"),
    UpgradeConflict: ProblemType("model-upgrade-conflict", 409, "The model upgrade cannot do that now"),
    RecalibrationRunning: ProblemType("recalibration-running", 409, "A recalibration is already queued or running"),
    CorsRefused: ProblemType("cors-refused", 400, "The cross-origin request is not allowed"),
    HeadersTooLarge: ProblemType("request-headers-too-large", 431, "The request's headers are too large"),
    RequestTimedOut: ProblemType("request-timeout", 408, "The request was sent too slowly"),
    MissingSignature: ProblemType("missing-signature", 409, "The image has no signature of the served model"),
    Busy: ProblemType("busy", 503, "Every signature slot is taken"),
    ServiceStarting: ProblemType("service-starting", 503, "The service is starting"),
    ModelNotReady: ProblemType("model-not-ready", 503, "No model or vocabulary is loaded"),
    NotReady: ProblemType("model-not-ready", 503, "No model or vocabulary is loaded"),
    StorageFull: ProblemType("insufficient-storage", 507, "The data directory's disk is full"),
    Exception: ProblemType("internal-error", 500, "Internal error"),
}

# HTTP errors the framework raises without a class of their own.
FRAMEWORK_PROBLEMS: dict[int, ProblemType] = {
    404: PROBLEMS[UnknownResource],
    405: ProblemType("method-not-allowed", 405, "The method is not allowed on this path"),
    422: PROBLEMS[RequestValidationError],
}


def problem_type_of(exc: BaseException) -> ProblemType | None:
    """The entry of `exc`'s class or its nearest base in `PROBLEMS` (None: only `Exception` matches)."""
    for cls in type(exc).__mro__:
        if cls is not Exception and cls in PROBLEMS:
            return PROBLEMS[cls]
    return None


class ValidationItem(BaseModel):
    """One invalid field of a validation-error."""

    model_config = ConfigDict(json_schema_extra={"examples": [
        {"loc": ["path", "tree_id"], "msg": "Input should be less than or equal to 9223372036854775807",
         "type": "less_than_equal"}]})

    loc: list[str | int] = Field(description="Where: `body`, `query`, `path` or `header`, then the field")
    msg: str
    type: str = Field(description="pydantic's error type, e.g. `less_than_equal`, `missing`, `json_invalid`")


class Problem(BaseModel):
    """The body of every 4xx/5xx answer (RFC 9457); members beyond the five standard ones depend on `type`."""

    model_config = ConfigDict(
        extra="allow",
        json_schema_extra={"examples": [{
            "type": "https://barkid.dev/problems/duplicate-image",
            "title": "The photo is already enrolled",
            "status": 409,
            "detail": "this photo is already enrolled on surface 3 as image 17",
            "instance": "/v1/surfaces/3/images",
            "existing_image_id": 17,
            "surface_id": 3,
        }]},
    )

    type: str = Field(description="Stable URI naming the kind of error (see the API documentation)")
    title: str = Field(description="Short summary of the type; the same for every answer of the type")
    status: int = Field(description="The HTTP status")
    detail: str = Field(description="What went wrong with this request")
    instance: str = Field(description="The request path")
    existing_image_id: int | None = Field(None, description="duplicate-image: the enrolled image")
    surface_id: int | None = Field(None, description="duplicate-image: the surface it is enrolled on")
    errors: list[ValidationItem] | None = Field(None, description="validation-error: each invalid field")
    max_bytes: int | None = Field(None, description="photo-too-large, request-too-large: the limit")
    max_pixels: int | None = Field(None, description="photo-too-many-pixels: the limit")
    max_photos: int | None = Field(None, description="too-many-photos: the limit")
    advice: str | None = Field(None, description="photo-blurred, photo-too-dark, photo-too-bright, "
                               "photo-too-few-keypoints, photo-too-little-bark: what to do to retake the photo")
    measured: float | None = Field(None, description="photo-blurred ... photo-too-little-bark: the photo's measure")
    limit: float | None = Field(None, description="photo-blurred ... photo-too-little-bark: the limit it missed")
    photo: int | None = Field(None, description="photo-blurred ... photo-too-little-bark: which photo of the "
                              "request (0-based)")
    retry_after_s: int | None = Field(None, description="busy, model-not-ready, idempotency-key-in-flight: also the "
                                      "Retry-After header")
    allowed: list[str] | None = Field(None, description="method-not-allowed: also the Allow header")
    job_status: str | None = Field(None, description="job-ended, job-not-ended, nothing-to-retry: the job's status")
    request_id: str | None = Field(None, description="The request's id, also its X-Request-ID header and in the "
                                   "server's log lines")


# What each status of a Problem answer can mean (the OpenAPI description of the status).
STATUS_PROBLEMS: dict[int, str] = {
    400: "bad-request, bad-photo, photo-too-small, repeated-photo, bad-archive, or photo-blurred, "
         "photo-too-dark, photo-too-bright, photo-too-few-keypoints, photo-too-little-bark (retake the photo)",
    401: "unauthorized: missing or unknown API key",
    403: "forbidden: the key's role is too low",
    404: "not-found: unknown id",
    409: "duplicate-image, already-exists, missing-signature or idempotency-key-in-flight",
    412: "precondition-failed: If-Match names an older version; read the resource again",
    413: "request-too-large, photo-too-large, photo-too-many-pixels or too-many-photos",
    415: "unsupported-media-type: a photo format that is not accepted",
    422: "validation-error (a parameter or field is missing, malformed or out of range), "
         "idempotency-key-reused, invalid-cursor, or photo-without-colour (a grey photo sent to a service "
         "that describes colour)",
    428: "precondition-required: send If-Match with the resource's ETag",
    503: "busy, model-not-ready or service-starting; send it again after Retry-After",
    507: "insufficient-storage: the disk is full; nothing was saved",
}


def problems(*statuses: int, notes: Mapping[int, str] | None = None) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` entries answered with a `Problem` (`notes` replace a status's description)."""
    notes = notes or {}
    return {status: {"model": Problem, "description": notes.get(status, STATUS_PROBLEMS[status])}
            for status in statuses}


# The OpenAPI answers of the API-key check (`app.security.authenticate`), shared by every /v1 router.
AUTH_ERRORS = problems(401, 403)


def problem_body(kind: ProblemType, detail: str, instance: str, **extensions: Any) -> dict[str, Any]:
    """The problem document of one answer; `request_id` is the id of the request being answered."""
    body = {"type": kind.uri, "title": kind.title, "status": kind.status, "detail": detail,
            "instance": instance, **extensions}
    if (request_id := current_request_id()) is not None:
        body.setdefault("request_id", request_id)
    return body


def problem_headers(extensions: Mapping[str, Any], headers: Mapping[str, str] | None = None) -> dict[str, str]:
    """`headers`, plus Retry-After and Allow where the extension members say them."""
    out = dict(headers or {})
    if (request_id := current_request_id()) is not None:
        out.setdefault(REQUEST_ID_HEADER, request_id)
    if "retry_after_s" in extensions:
        out["Retry-After"] = str(extensions["retry_after_s"])
    if "allowed" in extensions:
        out["Allow"] = ", ".join(extensions["allowed"])
    return out


def problem_of(exc: BaseException, settings_max_pixels: int | None = None) -> tuple[ProblemType, str, dict[str, Any]]:
    """(type, detail, extension members) of an exception in `PROBLEMS`."""
    kind = problem_type_of(exc) or PROBLEMS[Exception]
    extensions: dict[str, Any] = {}
    detail = str(exc)
    if isinstance(exc, (ApiError, RequestTooLarge)):
        detail, extensions = str(exc.detail), dict(exc.extensions)
    elif isinstance(exc, UnusablePhoto):
        extensions = {"advice": exc.advice, "measured": round(exc.measured, 4), "limit": exc.limit,
                      "photo": exc.photo}
    elif isinstance(exc, DuplicateImage):
        extensions = {"existing_image_id": exc.image_id, "surface_id": exc.surface_id}
    elif isinstance(exc, TooManyPixels):
        limit = getattr(exc, "max_pixels", None) or min(settings_max_pixels or MAX_IMAGE_PIXELS, MAX_IMAGE_PIXELS)
        extensions = {"max_pixels": limit}
    elif isinstance(exc, Busy):
        extensions = {"retry_after_s": exc.retry_after_s}
    elif isinstance(exc, NotReady):
        extensions = {"retry_after_s": NOT_READY_RETRY_AFTER_S}
    elif isinstance(exc, NotFound):
        detail = detail.strip("'\"")  # KeyError-like messages come quoted
    return kind, detail, extensions


def problem_response(kind: ProblemType, detail: str, instance: str, extensions: Mapping[str, Any] | None = None,
                     headers: Mapping[str, str] | None = None) -> JSONResponse:
    extensions = dict(extensions or {})
    return JSONResponse(problem_body(kind, detail, instance, **extensions), status_code=kind.status,
                        headers=problem_headers(extensions, headers), media_type=PROBLEM_MEDIA_TYPE)


def allowed_methods(routes: Sequence[BaseRoute], scope: Scope) -> list[str]:
    """Every method of every route whose path matches `scope` (the `Allow` header of a 405)."""
    methods: set[str] = set()
    for route in routes:
        if isinstance(route, Route) and route.methods and route.matches(scope)[0] is not Match.NONE:
            methods |= route.methods
    return sorted(methods)


def not_found(kind: str, ident: object) -> UnknownResource:
    """404 for an unknown tree / surface / image / job."""
    return UnknownResource(f"{kind} {ident!r} does not exist")


def validation_items(errors: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """pydantic's error list cut to what a client needs (no input echo, no context objects)."""
    return [{"loc": [p if isinstance(p, int) else printable(str(p)) for p in e.get("loc", ())],
             "msg": printable(str(e.get("msg", ""))), "type": str(e.get("type", ""))} for e in errors]


def install_error_handlers(app: FastAPI, routes: Sequence[BaseRoute],
                           on_error: Callable[[int], None] | None = None) -> None:
    """Answer every error class of `PROBLEMS`, HTTP errors and crashes with a problem document.

    A 405's `Allow` lists every method `routes` serve on the path. `on_error(status)` is called for
    every error answer (metrics).
    """

    def answer(request: Request, kind: ProblemType, detail: str, extensions: Mapping[str, Any] | None = None,
               headers: Mapping[str, str] | None = None) -> JSONResponse:
        if on_error is not None:
            on_error(kind.status)
        return problem_response(kind, detail, request.url.path, extensions, headers)

    def settings_max_pixels(request: Request) -> int | None:
        service = getattr(request.app.state, "service", None)
        return getattr(getattr(service, "settings", None), "max_pixels", None)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if (kind := problem_type_of(exc)) is not None:  # an HTTPException subclass of our own
            _, detail, extensions = problem_of(exc)
            return answer(request, kind, str(exc.detail), extensions, exc.headers)
        if exc.status_code == 400 and isinstance(exc.__cause__, ApiError):  # e.g. a body that stalled
            kind, detail, extensions = problem_of(exc.__cause__)
            return answer(request, kind, detail, extensions, exc.__cause__.headers)
        if exc.status_code == 400:
            # A body the framework could not decode (JSON with bad UTF-8 or nested too deep, a
            # broken multipart form): invalid like any other.
            cause = type(exc.__cause__).__name__ if exc.__cause__ is not None else str(exc.detail)
            if "json" in request.headers.get("content-type", ""):
                errors = [{"loc": ["body"], "msg": f"not valid JSON ({cause})", "type": "json_invalid"}]
            else:
                errors = [{"loc": ["body"], "msg": f"not a readable form ({cause})", "type": "form_invalid"}]
            return answer(request, PROBLEMS[RequestValidationError], f"invalid request: body: {errors[0]['msg']}",
                          {"errors": errors})
        if exc.status_code == 405:
            allowed = allowed_methods(routes, request.scope)
            return answer(request, FRAMEWORK_PROBLEMS[405],
                          f"method {request.method} is not allowed here; allowed: {', '.join(allowed)}",
                          {"allowed": allowed})
        kind = FRAMEWORK_PROBLEMS.get(exc.status_code)
        if kind is None:  # no type of its own: RFC 9457's about:blank, titled with the status phrase
            kind = ProblemType("", exc.status_code, HTTPStatus(exc.status_code).phrase)
            body = problem_body(kind, str(exc.detail), request.url.path) | {"type": "about:blank"}
            if on_error is not None:
                on_error(exc.status_code)
            return JSONResponse(body, status_code=exc.status_code, headers=exc.headers,
                                media_type=PROBLEM_MEDIA_TYPE)
        detail = str(exc.detail) if exc.status_code != 404 else f"no route {request.url.path}"
        return answer(request, kind, detail, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = validation_items(exc.errors())
        summary = "; ".join(f"{'.'.join(str(p) for p in e['loc'][1:]) or 'request'}: {e['msg']}" for e in errors)
        return answer(request, PROBLEMS[RequestValidationError], f"invalid request: {summary}", {"errors": errors})

    async def known_error(request: Request, exc: Exception) -> JSONResponse:
        kind, detail, extensions = problem_of(exc, settings_max_pixels(request))
        return answer(request, kind, detail, extensions, getattr(exc, "headers", None))

    for error_class in PROBLEMS:
        if error_class not in (Exception, RequestValidationError) and not issubclass(error_class,
                                                                                    StarletteHTTPException):
            app.add_exception_handler(error_class, known_error)

    @app.exception_handler(Exception)
    async def crash(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return answer(request, PROBLEMS[Exception], f"internal error ({type(exc).__name__}); see the server log")
