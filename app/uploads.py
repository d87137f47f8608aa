"""Upload limits and checks for untrusted request bodies: the key before the body, size caps while
streaming and safe file names.

The key is checked by an ASGI middleware before any byte of the body is received (401 / 403). The
body cap is enforced by another before any route runs: a `Content-Length` over the
cap is answered 413 without reading a byte, and a body that streams past the cap (chunked, or a
lying header) is cut off as soon as it does. Per-photo limits (bytes, pixels, decodability) are
checked by the routes once the multipart form is parsed (Starlette spools big parts to disk).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import PurePosixPath

import numpy as np
from fastapi import UploadFile
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.problems import (
    PROBLEM_MEDIA_TYPE,
    PROBLEMS,
    ApiError,
    PhotoTooLarge,
    PhotoTooSmall,
    RequestTooLarge,
    problem_body,
    problem_headers,
    problem_of,
)
from app.security import API_KEY_HEADER, Role
from indexer.core.channels import GREY, needs_colour, require_colour
from indexer.core.imageio import ImageError, TooManyPixels, decode_image, photo_size
from indexer.core.signatures import MIN_IMAGE_SIDE

_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")
# Stored upload names stay far below the 255-byte name limit of common file systems (with the
# staging prefix `00042_`).
MAX_FILE_NAME_BYTES = 128
MAX_SUFFIX_BYTES = 16


class BodyTooLarge(RequestTooLarge):
    """The request body is over the cap of its route (answered 413 request-too-large)."""

    def __init__(self, limit: int) -> None:
        super().__init__(limit, f"request body is larger than the {human_bytes(limit)} allowed for this endpoint")


def human_bytes(n: int) -> str:
    """`20 MB`, `512 MB`, `900 kB` (binary units, rounded)."""
    if n >= 1024 * 1024:
        return f"{n / (1024 * 1024):.0f} MB"
    return f"{n / 1024:.0f} kB"


class BodyLimitMiddleware:
    """Reject request bodies over `limit_for(path)` bytes while they stream in (413, nothing read after)."""

    def __init__(self, app: ASGIApp, limit_for: Callable[[str], int | None],
                 on_reject: Callable[[int], None] | None = None) -> None:
        self.app = app
        self.limit_for = limit_for
        self.on_reject = on_reject

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in {"GET", "HEAD", "OPTIONS", "DELETE"}:
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope["path"])
        if limit is None:
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > limit:
            if self.on_reject is not None:
                self.on_reject(413)
            await send_problem(send, scope, BodyTooLarge(limit))
            return
        received = 0
        response_started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal response_started
            if message["type"] == "http.response.start":
                response_started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge as exc:  # raised outside FastAPI's handlers (e.g. by a raw stream read)
            if response_started:
                raise
            if self.on_reject is not None:
                self.on_reject(413)
            await send_problem(send, scope, exc)


class KeyBeforeBodyMiddleware:
    """Check the `X-API-Key` header before a byte of the body is received: a request without a
    valid key, or with a role too low for its route, is answered 401 / 403 and its body never read.

    `role_for(scope)` is the role the route needs (None: no key needed, or no such route);
    `check_key(key, role)` raises `Unauthorized` / `Forbidden` (it runs in a worker thread: it
    queries the database). The routes' own key dependencies still run after this.
    """

    def __init__(self, app: ASGIApp, role_for: Callable[[Scope], Role | None],
                 check_key: Callable[[str | None, Role], object],
                 on_reject: Callable[[int], None] | None = None) -> None:
        self.app = app
        self.role_for = role_for
        self.check_key = check_key
        self.on_reject = on_reject

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        needed = self.role_for(scope) if scope["type"] == "http" else None
        if needed is not None:
            key = Headers(scope=scope).get(API_KEY_HEADER)
            try:
                await run_in_threadpool(self.check_key, key, needed)
            except ApiError as exc:
                if self.on_reject is not None:
                    self.on_reject(PROBLEMS[type(exc)].status)
                await send_problem(send, scope, exc)
                return
        await self.app(scope, receive, send)


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", []):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


async def send_problem(send: Send, scope: Scope, exc: ApiError | BodyTooLarge) -> None:
    """Answer `exc` as a problem document from a middleware (before any route, nothing read) and close."""
    kind, detail, extensions = problem_of(exc)
    body = json.dumps(problem_body(kind, detail, scope["path"], **extensions)).encode()
    headers = problem_headers(extensions, exc.headers)
    headers.pop("Connection", None)
    await send(
        {
            "type": "http.response.start",
            "status": kind.status,
            "headers": [
                (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
                *((k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in headers.items()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


def read_photo_bytes(upload: UploadFile, max_bytes: int) -> bytes:
    """The bytes of one uploaded photo; `PhotoTooLarge` when over `max_bytes`, `ImageError` when empty.

    Decodability and the pixel cap are checked by `indexer.core.imageio.decode_image`.
    """
    name = upload.filename or "photo"
    too_large = f"{name}: file is larger than the {human_bytes(max_bytes)} allowed per photo"
    if upload.size is not None and upload.size > max_bytes:
        raise PhotoTooLarge(too_large, max_bytes=max_bytes)
    upload.file.seek(0)
    data = upload.file.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise PhotoTooLarge(too_large, max_bytes=max_bytes)
    if not data:
        raise ImageError(f"{name}: empty file (0 bytes)")
    return data


def decode_photo(data: bytes, name: str, max_pixels: int, max_side: int | None = None,
                 channel: str = GREY) -> np.ndarray:
    """Decode an uploaded photo to the (H, W) uint8 grey its signature and checks read (the (H, W, 3)
    BGR colour when the signature's `channel` needs colour, `PhotoWithoutColour` for a grey photo
    then); ImageError for bad bytes or too many pixels.

    `indexer.core.imageio` refuses more than `indexer.MAX_IMAGE_PIXELS` before decoding; a lower
    `max_pixels` setting, and the smallest side a signature needs, are checked here, after decoding,
    on the photo's full size. `max_side`: the signature settings' working size, to decode a large
    photo reduced (`decode_image`); None = full size. Grey, not colour: the colour decode is freed
    before the request goes on to SIFT's pyramid, and the signature is the same bit for bit
    (docs/decisions/working-pixels.md).
    """
    colour = needs_colour(channel)
    image = decode_image(data, name=name, max_side=max_side, grey=not colour)
    if colour:
        require_colour(image, name)
    width, height = photo_size(image)
    if width * height > max_pixels:
        raise TooManyPixels(
            f"{name}: too many pixels ({width}x{height} = {width * height:,}; the limit is {max_pixels:,})"
        )
    if min(width, height) < MIN_IMAGE_SIDE:
        raise PhotoTooSmall(f"{name}: image too small for a signature ({width}x{height}; "
                         f"at least {MIN_IMAGE_SIDE} px on each side)")
    return image


def safe_file_name(name: str) -> str:
    """A file name that cannot leave its folder: the last path part, odd characters replaced, at most
    `MAX_FILE_NAME_BYTES` bytes (the stem is shortened, a short suffix is kept)."""
    base = PurePosixPath(name.replace("\\", "/")).name
    cleaned = _SAFE_NAME.sub("_", base).lstrip(".") or "photo"
    if len(cleaned) <= MAX_FILE_NAME_BYTES:  # ASCII only after the substitution: characters are bytes
        return cleaned
    suffix = PurePosixPath(cleaned).suffix
    if len(suffix) > MAX_SUFFIX_BYTES:
        suffix = ""
    return cleaned[: MAX_FILE_NAME_BYTES - len(suffix)] + suffix
