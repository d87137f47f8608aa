"""Security headers on every answer: the browser may not sniff a content type, frame the service
in another page, or send the page's URL on; the /ui page runs under a strict Content-Security-
Policy (its one script and style sheet from this origin, no inline script or style attribute,
calls only to this origin, photos from blob: URLs). The page keeps the API key in
sessionStorage, so no other script may ever run in it.

HSTS (`Strict-Transport-Security`) is sent by the TLS proxy in front of the service
(docs/operations.md#security-headers): the service itself speaks plain HTTP on 127.0.0.1.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

# The page: nothing but its own script, style sheet, API calls and blob: photos.
PAGE_POLICY = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
               "connect-src 'self'; form-action 'self'; base-uri 'none'; frame-ancestors 'none'")
# The OpenAPI pages load Swagger UI / ReDoc from their CDN with inline set-up: only framing is refused.
DOCS_POLICY = "frame-ancestors 'none'"
# API answers (JSON, photos, PNG drawings) are never documents that run anything.
API_POLICY = "default-src 'none'; frame-ancestors 'none'"
COMMON = ((b"x-content-type-options", b"nosniff"), (b"referrer-policy", b"no-referrer"),
          (b"x-frame-options", b"DENY"))


def policy_for(path: str) -> str:
    """The Content-Security-Policy of an answer on `path`."""
    if path == "/ui" or path.startswith("/ui/"):
        return PAGE_POLICY
    if path in ("/docs", "/redoc", "/docs/oauth2-redirect"):
        return DOCS_POLICY
    return API_POLICY


class SecurityHeadersMiddleware:
    """Adds `COMMON` and the path's Content-Security-Policy to every HTTP answer (middleware
    refusals included), unless the answer set them itself."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        added = (*COMMON, (b"content-security-policy", policy_for(scope["path"]).encode()))

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {name.lower() for name, _ in headers}
                headers.extend((name, value) for name, value in added if name not in present)
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)
