"""`create_app(settings)`: the barkid FastAPI application (OpenAPI at /docs).

Start-up (lifespan), in order: `alembic upgrade head` on the database; with `demo_if_empty` and no
enrolled photo, the synthetic demo forest is enrolled; the identifier is opened (its BoW index is
checked against the database and rebuilt when they differ); bulk enrollment jobs interrupted by a
crash are resumed or failed with the reason; the enrollment worker (and its callback sender) starts.
Shut-down stops the worker after its current photo and saves the index.

Middlewares, outermost first: request id, access log and per-route metrics
(`app.request_context`); security headers (`app.security_headers`); the body timeout
(`app.http_limits`); CORS when `cors_origins` is set (`app.cors`); the API-key check before
any body is read; the body cap per route; Idempotency-Key.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from app.cors import ProblemCORSMiddleware
from app.deps import route_role
from app.http_limits import BodyTimeoutMiddleware
from app.idempotency_middleware import IdempotencyMiddleware, document_idempotency
from app.problems import PROBLEM_MEDIA_TYPE, install_error_handlers
from app.request_context import RequestContextMiddleware
from app.routes import admin, calling_key, catalogue, enrollments, health, identifications, identify
from app.schemas import MAX_ROW_ID
from app.security import Role, authenticate
from app.security_headers import SecurityHeadersMiddleware
from app.service import Service
from app.settings import MAX_FORM_FILES, Settings
from app.stored_text import install_strict_forms
from app.ui import install_ui
from app.uploads import BodyLimitMiddleware, KeyBeforeBodyMiddleware
from indexer.pipeline.demo import DemoAccess, demo_access_if_empty

log = logging.getLogger("barkid.app")

DESCRIPTION = """Re-identify trees from photos of their bark (DeepBark signatures, BoW + geometric verification).

Every `/v1` endpoint needs an API key in the `X-API-Key` header (`barkid keys create --role ROLE`):
`identify` for field apps (identify, read), `enroll` for operators (create trees, surfaces, photos,
bulk enrollments), `admin` for deletes. Every error answer is an RFC 9457 problem document
(`application/problem+json`): `type` (a stable URI, `https://barkid.dev/problems/<name>`), `title`,
`status`, `detail`, `instance` (the request path), and members of its type such as
`existing_image_id` (duplicate-image) or `retry_after_s` (busy).
"""


def body_limits(settings: Settings) -> Callable[[str], int | None]:
    """Request-body cap per path: five photos for identify, many for surfaces / images, the bulk cap
    for enrollments, 1 MB for JSON bodies."""

    def limit_for(path: str) -> int | None:
        if path == "/v1/identify":
            return settings.max_identify_request_bytes
        if path == "/v1/enrollments":
            return settings.max_bulk_bytes
        if path.startswith("/v1/trees/") and path.endswith("/surfaces") or path.startswith("/v1/surfaces/"):
            return settings.max_request_bytes
        return 1024 * 1024

    return limit_for


def key_check(service: Service) -> Callable[[str | None, Role], object]:
    """Authenticate a key for `KeyBeforeBodyMiddleware` (401 / 403); before the database is open
    the request goes on, and the route's own dependency answers 503."""

    def check(key: str | None, needed: Role) -> object:
        if service.store is None:
            return None
        with service.store.sessionmaker() as session:
            return authenticate(session, key, needed)

    return check


def _integral_bounds(node: Any) -> None:
    """Bounds FastAPI wrote as floats (2**63 - 1 comes out as 9.223372036854776e18, past the
    database range) back to the integers they were declared as."""
    if isinstance(node, dict):
        for key, value in node.items():
            if key in ("minimum", "maximum") and isinstance(value, float) and value.is_integer():
                node[key] = MAX_ROW_ID if value == float(MAX_ROW_ID) else int(value)
            else:
                _integral_bounds(value)
    elif isinstance(node, list):
        for item in node:
            _integral_bounds(item)


# Files the multipart parser takes in one request (`app.settings.MAX_FORM_FILES`): more are 422
# whatever the settings. A bulk request's loose photos are one fewer (the zip is a file too).


def _form_fields(schema: dict[str, Any], max_files: int) -> None:
    """A multipart form field is sent or left out, never null: `anyOf [X, null]` becomes X. A list
    of files holds 1 to `max_files` (or to the route's own lower limit: identify's 5)."""
    for name, prop in schema.get("properties", {}).items():
        branches = [b for b in prop.get("anyOf", ()) if b.get("type") != "null"]
        if len(branches) == 1 and len(prop["anyOf"]) == 2:
            del prop["anyOf"]
            prop.update(branches[0])
        if prop.get("type") == "array" and prop.get("items", {}).get("format") == "binary":
            prop.update(minItems=1, maxItems=min(max_files, prop.get("maxItems", max_files)))


def api_openapi(app: FastAPI, settings: Settings) -> Callable[[], dict[str, Any]]:
    """The app's OpenAPI document: every error answer as `application/problem+json`, no FastAPI
    validation-error schemas (never sent: validation errors are problem documents too), form
    fields as they can be sent, and the photo-count limits of `settings`."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, summary=app.summary,
                             description=app.description, routes=app.routes)
        _integral_bounds(schema)
        for path, path_item in schema.get("paths", {}).items():
            for operation in path_item.values():
                for status, response in operation.get("responses", {}).items():
                    content = response.get("content", {})
                    json_body = content.get("application/json", {}).get("schema", {})
                    if status[0] in "45" and json_body.get("$ref") == "#/components/schemas/Problem":
                        content[PROBLEM_MEDIA_TYPE] = content.pop("application/json")
        schemas = schema.get("components", {}).get("schemas", {})
        for name in ("HTTPValidationError", "ValidationError"):
            schemas.pop(name, None)
        for name, body in schemas.items():
            if name.startswith("Body_"):
                bulk = name == "Body_createEnrollment"
                _form_fields(body, min(settings.max_bulk_files, MAX_FORM_FILES - 1) if bulk
                             else min(settings.max_photos_per_request, MAX_FORM_FILES))
        document_idempotency(schema)
        app.openapi_schema = schema
        return schema

    return openapi


def create_app(settings: Settings | None = None) -> FastAPI:
    """The application for `settings` (default: from the environment)."""
    settings = settings or Settings()
    install_strict_forms()  # multipart text is UTF-8 or a 422, never Latin-1 mojibake
    service = Service(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = service.open_store()
        demo: DemoAccess | None = None
        if settings.demo_if_empty:
            demo = demo_access_if_empty(store, descriptor=settings.descriptor, precision=settings.precision,
                                        trees=settings.demo_trees, gv_alpha=settings.gv_alpha,
                                        gv_rho=settings.gv_rho, query_max_side=settings.query_max_side,
                                        similarity_tolerance=settings.similarity_tolerance,
                                        weights_dir=settings.weights_dir)
        if service.try_identifier() is None:
            log.warning("not ready: %s", service.identifier_error)
        service.start_bulk_enrollment()
        resumed = service.upgrades.resume()
        if resumed is not None:
            service.startup_notes.append(resumed)
            log.info(resumed)
        if demo is not None:
            print(f"\nbarkid demo ready. Identify a held-out photo with:\n\n  {demo.curl(settings.public_url)}\n",
                  flush=True)
        try:
            yield
        finally:
            service.bulk.stop()
            service.close()

    app = FastAPI(
        title="barkid",
        version="0.1.0",
        summary="Tree re-identification from bark photos",
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.service = service

    def count_error(status: int) -> None:
        service.metrics.http_errors.labels(status=str(status)).inc()

    routers = (identify.router, catalogue.router, enrollments.router, health.router, calling_key.router,
               identifications.router, admin.router)
    for router in routers:
        app.include_router(router)
    install_ui(app)  # /ui: the browser page over the /v1 API
    # Every route with its full path (the app's own, /docs and /openapi.json, and the routers').
    routes = [*app.routes, *(route for router in routers for route in router.routes)]
    app.add_middleware(IdempotencyMiddleware, store_of=lambda: service.store, ttl_s=settings.idempotency_ttl_s,
                       lease_s=settings.idempotency_lease_s, on_reject=count_error)
    app.add_middleware(BodyLimitMiddleware, limit_for=body_limits(settings), on_reject=count_error)
    # Added after the body cap, so it runs before it: no body is read, nor its size checked, before the key is.
    app.add_middleware(KeyBeforeBodyMiddleware, role_for=lambda scope: route_role(routes, scope),
                       check_key=key_check(service), on_reject=count_error)
    if settings.cors_origin_list:  # preflights carry no key: answered before the key check
        app.add_middleware(ProblemCORSMiddleware, origins=settings.cors_origin_list)
    # A body that stalls is a 408 wherever it is being read (the idempotency spool, a form parser).
    app.add_middleware(BodyTimeoutMiddleware, timeout_s=settings.body_timeout_s, min_rate=settings.min_body_rate,
                       on_reject=count_error)
    # Every answer (middleware refusals included) carries the security headers (`app.security_headers`).
    app.add_middleware(SecurityHeadersMiddleware)
    # Outermost: every answer (middleware refusals included) has a request id, a log line and metrics.
    app.add_middleware(RequestContextMiddleware, routes=lambda: routes, observe=service.metrics.observe_request)
    install_error_handlers(app, routes, on_error=count_error)
    app.openapi = api_openapi(app, settings)  # type: ignore[method-assign]
    return app
