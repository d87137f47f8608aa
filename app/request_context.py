"""The id of the request being answered, and the middleware that gives every request one.

`RequestContextMiddleware` (outermost of the app's middlewares) takes the client's `X-Request-ID`
when it is sane (1 to 128 characters of `A-Z a-z 0-9 - _ . : / + = @ ~`), else makes one (32 hex
digits); the id is returned in the `X-Request-ID` header of every answer, is in the access log line,
the problem body (`request_id`), every log record written while the request runs and the
identification log. The same middleware counts each request and its latency per route template
(`app.prometheus`), never per raw path.
"""

from __future__ import annotations

import logging
import re
import time
import uuid
from collections.abc import Callable, Sequence
from contextvars import ContextVar

from starlette.datastructures import MutableHeaders
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

REQUEST_ID_HEADER = "X-Request-ID"
SANE_REQUEST_ID = re.compile(r"[A-Za-z0-9._~:/+=@-]{1,128}")
# The route label of a request no route matches (unknown paths would otherwise each be a series).
UNMATCHED_ROUTE = "unmatched"

_request_id: ContextVar[str | None] = ContextVar("barkid_request_id", default=None)
access_log = logging.getLogger("barkid.access")


def current_request_id() -> str | None:
    """The id of the request this code runs for (None outside a request)."""
    return _request_id.get()


def request_id_from(header: str | None) -> str:
    """The client's id when it is sane, else a new random one."""
    if header is not None and SANE_REQUEST_ID.fullmatch(header):
        return header
    return uuid.uuid4().hex


def route_template(routes: Sequence[BaseRoute], scope: Scope) -> str:
    """The path template of the route serving `scope` (`/v1/trees/{tree_id}`), or `unmatched`."""
    route = scope.get("route")
    if route is not None and isinstance(getattr(route, "path", None), str):
        return route.path
    for candidate in routes:  # a request answered by a middleware before routing (401, 413)
        if candidate.matches(scope)[0] is not Match.NONE and isinstance(getattr(candidate, "path", None), str):
            return candidate.path
    return UNMATCHED_ROUTE


class RequestContextMiddleware:
    """Request id in, `X-Request-ID` out, one access log line and `observe(method, route, status,
    seconds)` per HTTP request (a crash counts as its 500)."""

    def __init__(self, app: ASGIApp, *, routes: Callable[[], Sequence[BaseRoute]],
                 observe: Callable[[str, str, int, float], None]) -> None:
        self.app = app
        self.routes = routes
        self.observe = observe

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        header = next((v.decode("latin-1") for k, v in scope.get("headers", []) if k == b"x-request-id"), None)
        request_id = request_id_from(header)
        _request_id.set(request_id)  # each request runs in a task of its own: nothing leaks to the next
        started = time.perf_counter()
        status = 500

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                headers = MutableHeaders(scope=message)
                if REQUEST_ID_HEADER not in headers:
                    headers.append(REQUEST_ID_HEADER, request_id)
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            status = 500
            raise
        finally:
            seconds = time.perf_counter() - started
            route = route_template(self.routes(), scope)
            method = scope.get("method", "")
            self.observe(method, route, status, seconds)
            client = scope.get("client")
            access_log.info('%s "%s %s" %d %.1f ms request_id=%s', client[0] if client else "-", method,
                            scope.get("path", ""), status, seconds * 1e3, request_id,
                            extra={"method": method, "path": scope.get("path", ""), "route": route,
                                   "status": status, "duration_ms": round(seconds * 1e3, 3),
                                   "client": client[0] if client else None})
