"""Typed FastAPI dependencies: the service, its settings, a database session, the identifier, keys.

Routes declare what they need as annotated parameters, e.g. `caller: EnrollKey` (401/403 unless the
`X-API-Key` header carries a key of role enroll or admin) or `identifier: IdentifierDep` (503 while
no model is loaded).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from fastapi.security import APIKeyHeader
from sqlalchemy.orm import Session
from starlette.routing import BaseRoute, Match
from starlette.types import Scope

from app.jobs.bulk_enrollment import BulkEnrollment
from app.problems import NOT_READY_RETRY_AFTER_S, ModelNotReady, ServiceStarting
from app.prometheus import Metrics
from app.security import API_KEY_HEADER, Caller, Role, authenticate
from app.service import Service, ServiceUnavailable
from app.settings import Settings
from indexer.serving.identifier import Identifier
from indexer.store.database import Store

api_key_header = APIKeyHeader(
    name=API_KEY_HEADER,
    auto_error=False,
    description="API key (`barkid keys create --role lookup|identify|enroll|admin`).",
)


def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]


def get_settings(service: ServiceDep) -> Settings:
    return service.settings


def get_metrics(service: ServiceDep) -> Metrics:
    return service.metrics


def get_store(service: ServiceDep) -> Store:
    if service.store is None:
        raise ServiceStarting("the database is not open yet", retry_after_s=1)
    return service.store


SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
StoreDep = Annotated[Store, Depends(get_store)]


def get_session(store: StoreDep) -> Iterator[Session]:
    """A read session (no transaction kept open). Writes open their own `store.session()` so that
    the answer is sent only after their commit."""
    with store.sessionmaker() as session:
        yield session


SessionDep = Annotated[Session, Depends(get_session)]


def get_identifier(service: ServiceDep) -> Identifier:
    try:
        return service.identifier()
    except ServiceUnavailable as exc:
        raise ModelNotReady(str(exc), retry_after_s=NOT_READY_RETRY_AFTER_S) from None


IdentifierDep = Annotated[Identifier, Depends(get_identifier)]


def get_bulk_enrollment(service: ServiceDep) -> BulkEnrollment:
    if service.bulk is None:
        raise ServiceStarting("bulk enrollment is not started yet", retry_after_s=1)
    return service.bulk


BulkEnrollmentDep = Annotated[BulkEnrollment, Depends(get_bulk_enrollment)]


class RequireKey:
    """A dependency that authenticates the request's key and checks it has at least `role`."""

    def __init__(self, role: Role) -> None:
        self.role = role

    def __call__(self, store: StoreDep, key: Annotated[str | None, Security(api_key_header)]) -> Caller:
        with store.sessionmaker() as session:
            return authenticate(session, key, self.role)


def require(role: Role) -> RequireKey:
    """The key dependency of `role` (its role is what `route_role` reads)."""
    return RequireKey(role)


def _dependant_role(dependant: Dependant) -> Role | None:
    roles = [d.call.role for d in dependant.dependencies if isinstance(d.call, RequireKey)]
    roles += [r for d in dependant.dependencies if (r := _dependant_role(d)) is not None]
    return max(roles, default=None)


def route_role(routes: Sequence[BaseRoute], scope: Scope) -> Role | None:
    """The role the route for `scope` (path and method) needs, read from its key dependency; None
    when no route matches or the route needs no key."""
    for route in routes:
        if isinstance(route, APIRoute) and route.matches(scope)[0] is Match.FULL:
            return _dependant_role(route.dependant)
    return None


LookupKey = Annotated[Caller, Depends(require(Role.lookup))]
IdentifyKey = Annotated[Caller, Depends(require(Role.identify))]
EnrollKey = Annotated[Caller, Depends(require(Role.enroll))]
AdminKey = Annotated[Caller, Depends(require(Role.admin))]
