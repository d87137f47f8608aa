"""CORS for browser clients (`BARKID_CORS_ORIGINS`), with Starlette's `CORSMiddleware`.

The request headers a client may send are the API's own (`X-API-Key`, `Idempotency-Key`,
`If-Match`, `X-Request-ID`, `Content-Type`); the answers' `ETag`, `Retry-After`, `Link`,
`Location` and `X-Request-ID` are readable by the page. A preflight the settings refuse (origin,
method or header) is answered 400 `cors-refused` as a problem document, like every other error,
instead of Starlette's plain text.
"""

from __future__ import annotations

import json

from starlette.datastructures import Headers
from starlette.middleware.cors import CORSMiddleware
from starlette.responses import Response
from starlette.types import ASGIApp, Receive, Scope, Send

from app.problems import PROBLEM_MEDIA_TYPE, CorsRefused, problem_body, problem_headers, problem_of

ALLOW_HEADERS = ("X-API-Key", "Idempotency-Key", "If-Match", "X-Request-ID", "Content-Type")
EXPOSE_HEADERS = ("ETag", "Retry-After", "Link", "Location", "X-Request-ID")
ALLOW_METHODS = ("GET", "POST", "PUT", "PATCH", "DELETE")
PREFLIGHT_MAX_AGE_S = 600


class ProblemCORSMiddleware(CORSMiddleware):
    """`CORSMiddleware` whose refused preflights are problem documents."""

    def __init__(self, app: ASGIApp, origins: list[str]) -> None:
        super().__init__(app, allow_origins=origins, allow_methods=ALLOW_METHODS, allow_headers=ALLOW_HEADERS,
                         expose_headers=EXPOSE_HEADERS, allow_credentials=False, max_age=PREFLIGHT_MAX_AGE_S)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "OPTIONS":
            headers = Headers(scope=scope)
            if "origin" in headers and "access-control-request-method" in headers:
                answer = self.preflight_response(request_headers=headers)
                if answer.status_code >= 400:
                    answer = _refused(answer, scope["path"])
                await answer(scope, receive, send)
                return
        await super().__call__(scope, receive, send)


def _refused(answer: Response, path: str) -> Response:
    """Starlette's plain-text refusal of a preflight as a `cors-refused` problem (its headers kept)."""
    refused = bytes(answer.body).decode(errors="replace")
    kind, detail, extensions = problem_of(CorsRefused(f"CORS preflight refused: {refused.lower()}"))
    headers = {k: v for k, v in answer.headers.items() if k.lower() not in ("content-type", "content-length")}
    body = json.dumps(problem_body(kind, detail, path, **extensions)).encode()
    return Response(body, status_code=kind.status, headers=problem_headers(extensions, headers),
                    media_type=PROBLEM_MEDIA_TYPE)
