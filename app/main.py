"""`create_app(settings)`: the barkid FastAPI application (OpenAPI at /docs).

Start-up (lifespan), in order: `alembic upgrade head` on the database; with `demo_if_empty` and no
enrolled photo, the synthetic demo forest is enrolled; the identifier is opened (its BoW index is
checked against the database and rebuilt when they differ); bulk enrollment jobs interrupted by a
crash are resumed or failed with the reason; the enrollment worker starts. Shut-down stops the
worker after its current photo and saves the index.
"""

from __future__ import annotations

import json
import logging
import shlex
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from sqlalchemy import func, select

from app.errors import install_error_handlers
from app.jobs import EnrollmentWorker
from app.routes import catalogue, enrollments, health, identify
from app.service import Service
from app.settings import Settings
from app.uploads import BodyLimitMiddleware

log = logging.getLogger("barkid.app")

DESCRIPTION = """Re-identify trees from photos of their bark (DeepBark signatures, BoW + geometric verification).

Every `/v1` endpoint needs an API key in the `X-API-Key` header (`barkid keys create --role ROLE`):
`identify` for field apps (identify, read), `enroll` for operators (create trees, surfaces, photos,
bulk enrollments), `admin` for deletes. Errors are JSON: `{"error": code, "message": text}`.
"""


def body_limits(settings: Settings):
    """Request-body cap per path: one photo for identify, many for surfaces / images, the bulk cap
    for enrollments, 1 MB for JSON bodies."""

    def limit_for(path: str) -> int | None:
        if path == "/v1/identify":
            return settings.max_single_photo_request_bytes
        if path == "/v1/enrollments":
            return settings.max_bulk_bytes
        if path.startswith("/v1/trees/") and path.endswith("/surfaces") or path.startswith("/v1/surfaces/"):
            return settings.max_request_bytes
        return 1024 * 1024

    return limit_for


def database_is_empty(service: Service) -> bool:
    from indexer.store.schema import ImageRecord

    with service.store.sessionmaker() as session:
        return not session.scalar(select(func.count()).select_from(ImageRecord))


def demo_curl(service: Service, key: str, photo: Path) -> str:
    """The command line that identifies `photo` with the demo key."""
    url = service.settings.public_url.rstrip("/") + "/v1/identify"
    return f"curl -s -H {shlex.quote('X-API-Key: ' + key)} -F {shlex.quote('photo=@' + str(photo))} {url}"


def enroll_demo(service: Service) -> str | None:
    """Enroll the demo forest into an empty database and create an identify key for it; returns the
    curl line that identifies a held-out photo. The key is kept (mode 0600) in <data>/demo/demo_key.json
    so that later starts with `--demo-if-empty` print the line again."""
    from indexer.pipeline.index import enroll_demo_forest
    from indexer.store.keys import create_api_key

    demo_dir = service.settings.data_dir / "demo"
    key_file = demo_dir / "demo_key.json"
    if not database_is_empty(service):
        if not key_file.exists():
            return None
        saved = json.loads(key_file.read_text())
        return demo_curl(service, saved["key"], Path(saved["photo"]))
    log.info("empty database: enrolling the synthetic demo forest (descriptor %s)", service.settings.descriptor)
    forest = enroll_demo_forest(service.store, descriptor=service.settings.descriptor,
                                precision=service.settings.precision, root=demo_dir,
                                trees=service.settings.demo_trees, gv_alpha=service.settings.gv_alpha,
                                gv_rho=service.settings.gv_rho, progress=True)
    with service.store.session() as session:
        key, _ = create_api_key(session, "identify", "demo")
    tree, photos = next((t, p) for t, p in sorted(forest.held_out.items()) if p)
    photo = Path(photos[0]).resolve()
    demo_dir.mkdir(parents=True, exist_ok=True)
    key_file.touch(mode=0o600)
    key_file.write_text(json.dumps({"key": key, "photo": str(photo), "expected_tree": tree}))
    log.info("demo forest: %d trees, %d photos enrolled", len(forest.trees), forest.enrolled_images)
    return demo_curl(service, key, photo)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The application for `settings` (default: from the environment)."""
    settings = settings or Settings()
    service = Service(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service.open_store()
        curl = enroll_demo(service) if settings.demo_if_empty else None
        if service.try_identifier() is None:
            log.warning("not ready: %s", service.identifier_error)
        service.worker = EnrollmentWorker(service)
        service.startup_notes.extend(service.worker.recover())
        service.worker.start()
        if curl:
            print(f"\nbarkid demo ready. Identify a held-out photo with:\n\n  {curl}\n", flush=True)
        try:
            yield
        finally:
            service.worker.stop()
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

    app.add_middleware(BodyLimitMiddleware, limit_for=body_limits(settings), on_reject=count_error)
    install_error_handlers(app, on_error=count_error)
    for router in (identify.router, catalogue.router, enrollments.router, health.router):
        app.include_router(router)
    return app
