"""One JSON shape for every error answer: `{"error": "<code>", "message": "<what went wrong>"}`.

Clients branch on `error`, people read `message`; validation errors add `details` (pydantic's list).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import BaseRoute, Match, Route
from starlette.types import Scope

from indexer.core.imageio import ImageError, TooManyPixels, UnsupportedFormat
from indexer.serving.errors import (
    AlreadyExists,
    DuplicateImage,
    IdentifyError,
    MissingSignature,
    NotFound,
    NotReady,
)

log = logging.getLogger("barkid.app")

# What FastAPI answers (400) when a JSON body cannot be decoded at all; answered 422 like other invalid bodies.
FASTAPI_BODY_PARSE_ERROR = "There was an error parsing the body"

# The serving layer's errors and the status each answers with (a subclass takes its own entry).
SERVING_ERROR_STATUS: dict[type[Exception], int] = {
    IdentifyError: 400,
    NotFound: 404,
    DuplicateImage: 409,
    AlreadyExists: 409,
    MissingSignature: 409,
    NotReady: 503,
}

ERROR_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "too_large",
    415: "unsupported_media_type",
    422: "invalid_request",
    500: "internal_error",
    503: "unavailable",
}


class ErrorResponse(BaseModel):
    """The body of every 4xx/5xx answer."""

    error: str
    message: str
    details: list[dict[str, Any]] | None = None


# The OpenAPI answers of the API-key check (`app.security.authenticate`), shared by every /v1 router.
AUTH_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorResponse, "description": "Missing or unknown API key"},
    403: {"model": ErrorResponse, "description": "The key's role is too low"},
}


def allowed_methods(routes: Sequence[BaseRoute], scope: Scope) -> list[str]:
    """Every method of every route whose path matches `scope` (the `Allow` header of a 405)."""
    methods: set[str] = set()
    for route in routes:
        if isinstance(route, Route) and route.methods and route.matches(scope)[0] is not Match.NONE:
            methods |= route.methods
    return sorted(methods)


def error_body(status: int, message: str, details: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The JSON error document for `status`."""
    body: dict[str, Any] = {"error": ERROR_CODES.get(status, "error"), "message": message}
    if details is not None:
        body["details"] = details
    return body


def not_found(kind: str, ident: object) -> HTTPException:
    """404 for an unknown tree / surface / image / job."""
    return HTTPException(404, f"{kind} {ident!r} does not exist")


def image_error_status(exc: ImageError) -> int:
    """413 for a photo with too many pixels, 400 for empty / non-image / truncated bytes."""
    if isinstance(exc, TooManyPixels):
        return 413
    return 415 if isinstance(exc, UnsupportedFormat) else 400


def install_error_handlers(app: FastAPI, routes: Sequence[BaseRoute],
                           on_error: Callable[[int], None] | None = None) -> None:
    """Answer HTTP errors, validation errors, bad images and crashes with the JSON error shape.

    A 405's `Allow` lists every method `routes` serve on the path. `on_error(status)` is called for
    every error answer (metrics).
    """

    def answer(status: int, message: str, details: list[dict[str, Any]] | None = None,
               headers: Mapping[str, str] | None = None) -> JSONResponse:
        if on_error is not None:
            on_error(status)
        return JSONResponse(error_body(status, message, details), status_code=status, headers=headers)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400 and exc.detail == FASTAPI_BODY_PARSE_ERROR and exc.__cause__ is not None:
            # A JSON body FastAPI could not decode (bad UTF-8, nesting too deep): invalid like any other.
            details = [{"loc": ["body"], "msg": f"not valid JSON ({type(exc.__cause__).__name__})",
                        "type": "json_invalid"}]
            return answer(422, f"invalid request: body: {details[0]['msg']}", details)
        if exc.status_code == 405:
            allowed = ", ".join(allowed_methods(routes, request.scope))
            return answer(405, f"method {request.method} is not allowed here; allowed: {allowed}",
                          headers={"Allow": allowed})
        return answer(exc.status_code, str(exc.detail), headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")} for e in exc.errors()
        ]
        summary = "; ".join(f"{'.'.join(str(p) for p in e['loc'][1:]) or 'request'}: {e['msg']}" for e in errors)
        return answer(422, f"invalid request: {summary}", errors)

    @app.exception_handler(ImageError)
    async def bad_image(request: Request, exc: ImageError) -> JSONResponse:
        return answer(image_error_status(exc), str(exc))

    async def serving_error(request: Request, exc: Exception) -> JSONResponse:
        status = SERVING_ERROR_STATUS[next(k for k in type(exc).__mro__ if k in SERVING_ERROR_STATUS)]
        return answer(status, str(exc).strip("'\"") if isinstance(exc, NotFound) else str(exc))

    for error_class in SERVING_ERROR_STATUS:
        app.add_exception_handler(error_class, serving_error)

    @app.exception_handler(Exception)
    async def crash(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return answer(500, f"internal error ({type(exc).__name__}); see the server log")
