"""Upload limits and checks for untrusted request bodies: the key before the body, size caps while
streaming, and safe zips.

The key is checked by an ASGI middleware before any byte of the body is received (401 / 403). The
body cap is enforced by another before any route runs: a `Content-Length` over the
cap is answered 413 without reading a byte, and a body that streams past the cap (chunked, or a
lying header) is cut off as soon as it does. Per-photo limits (bytes, pixels, decodability) are
checked by the routes once the multipart form is parsed (Starlette spools big parts to disk).
"""

from __future__ import annotations

import json
import re
import stat
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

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
from indexer.core.imageio import ImageError, TooManyPixels, decode_image, photo_size
from indexer.core.naming import is_photo
from indexer.core.signatures import MIN_IMAGE_SIDE

_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")
# Stored upload names stay far below the 255-byte name limit of common file systems (with the
# staging prefix `00042_`).
MAX_FILE_NAME_BYTES = 128
MAX_SUFFIX_BYTES = 16
# Photos (JPEG, PNG) barely compress: a higher ratio means a zip bomb, not a photo.
MAX_MEMBER_RATIO = 200
MAX_TOTAL_RATIO = 20
# Central-directory bytes per entry: a 46-byte header, a name, a few extra fields (honest entries
# take 100-200). A larger directory is refused before it is parsed, so its size bounds the work.
MAX_DIRECTORY_BYTES_PER_ENTRY = 256
_END_OF_DIRECTORY = b"PK\x05\x06"
_ZIP64_END_OF_DIRECTORY = b"PK\x06\x06"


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
            await _send_problem(send, scope, BodyTooLarge(limit))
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
            await _send_problem(send, scope, exc)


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
                await _send_problem(send, scope, exc)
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


async def _send_problem(send: Send, scope: Scope, exc: ApiError | BodyTooLarge) -> None:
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


def decode_photo(data: bytes, name: str, max_pixels: int, max_side: int | None = None) -> np.ndarray:
    """Decode an uploaded photo (H, W, 3) uint8 BGR; ImageError for bad bytes or too many pixels.

    `indexer.core.imageio` refuses more than `indexer.MAX_IMAGE_PIXELS` before decoding; a lower
    `max_pixels` setting, and the smallest side a signature needs, are checked here, after decoding,
    on the photo's full size. `max_side`: the signature settings' working size, to decode a large
    JPEG reduced (`decode_image`); None = full size.
    """
    image = decode_image(data, name=name, max_side=max_side)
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


@dataclass(frozen=True)
class ZipMember:
    """One photo inside a Bark-Id-layout zip: `<surface_id>/<file>` (surface_id = `<tree>_<frame>`)."""

    name: str  # path inside the zip
    surface_label: str  # the folder, e.g. EL-tree-3_frame-1
    file_name: str
    size: int  # uncompressed bytes, as the zip declares them


def zip_directory_size(path: Path) -> tuple[int, int] | None:
    """(entries, central-directory bytes) as the zip's end record declares them, read from its
    last 64 kB without parsing the directory; None when there is no end record."""
    with open(path, "rb") as file:
        file.seek(0, 2)
        length = file.tell()
        file.seek(max(0, length - 65_536 - 22))
        tail = file.read()
        at = tail.rfind(_END_OF_DIRECTORY)
        if at < 0 or int.from_bytes(tail[at + 20:at + 22], "little") != len(tail) - at - 22:
            return None  # no end record, or the signature is inside the zip's comment
        entries = int.from_bytes(tail[at + 10:at + 12], "little")
        size = int.from_bytes(tail[at + 12:at + 16], "little")
        if (entries == 0xFFFF or size == 0xFFFFFFFF) and at >= 20:  # zip64: the locator sits before the record
            offset = int.from_bytes(tail[at - 12:at - 4], "little")
            file.seek(min(offset, length))
            record = file.read(56)
            if len(record) == 56 and record.startswith(_ZIP64_END_OF_DIRECTORY):
                entries = int.from_bytes(record[32:40], "little")
                size = int.from_bytes(record[40:48], "little")
    return entries, size


def check_bark_id_zip(path: Path, *, max_members: int, max_member_bytes: int, max_total_bytes: int,
                      max_entries: int) -> list[ZipMember]:
    """The photos of a Bark-Id-layout zip, after checking it is safe to extract; ValueError otherwise.

    Refused: not a zip, more than `max_entries` entries of any kind (folders and skipped files
    count; the end record's count and directory size are checked before the directory is parsed), encrypted members, links, absolute paths or `..`, photos not exactly one folder deep,
    more than `max_members` photos, a member over `max_member_bytes`, all entries together over
    `max_total_bytes` uncompressed, a compression ratio over `MAX_MEMBER_RATIO` for one member or
    over `MAX_TOTAL_RATIO` for all of them (zip bombs). Non-photo files and `__MACOSX/` are skipped.
    """
    directory = zip_directory_size(path)
    if directory is not None:
        entries, size = directory
        if entries > max_entries:
            raise ValueError(f"zip holds {entries:,} entries; at most {max_entries:,} are accepted")
        if size > MAX_DIRECTORY_BYTES_PER_ENTRY * max(entries, 1):
            raise ValueError(f"zip directory of {human_bytes(size)} is too large for its {entries:,} entries")
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ValueError(f"not a readable zip file ({exc})") from None
    members: list[ZipMember] = []
    with archive:
        infos = archive.infolist()
        if len(infos) > max_entries:
            raise ValueError(f"zip holds {len(infos):,} entries; at most {max_entries:,} are accepted")
        total = sum(info.file_size for info in infos)
        if total > max_total_bytes:
            raise ValueError(f"zip content is larger than {human_bytes(max_total_bytes)} uncompressed")
        compressed = sum(info.compress_size for info in infos)
        if total > MAX_TOTAL_RATIO * max(compressed, 1):
            raise ValueError(f"zip has a suspicious compression ratio ({total / max(compressed, 1):.0f}:1 "
                             f"over all entries; photos compress less than {MAX_TOTAL_RATIO}:1)")
        for info in infos:
            name = info.filename
            if info.is_dir():
                continue
            parts = PurePosixPath(name.replace("\\", "/")).parts
            if name.startswith(("/", "\\")) or ".." in parts or (parts and ":" in parts[0]):
                raise ValueError(f"zip member {name!r} has an unsafe path")
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise ValueError(f"zip member {name!r} is a link")
            if info.flag_bits & 0x1:
                raise ValueError(f"zip member {name!r} is encrypted")
            if parts and parts[0] == "__MACOSX" or PurePosixPath(name).name.startswith("."):
                continue
            if not is_photo(PurePosixPath(name)):  # masks (<stem>_mask.png) are no photos
                continue
            if len(parts) != 2:
                raise ValueError(
                    f"zip member {name!r} is not in the Bark-Id layout <tree>_<frame>/<photo> (one folder deep)"
                )
            if info.file_size > max_member_bytes:
                raise ValueError(f"zip member {name!r} is larger than {human_bytes(max_member_bytes)}")
            if info.compress_size and info.file_size / info.compress_size > MAX_MEMBER_RATIO:
                raise ValueError(f"zip member {name!r} has a suspicious compression ratio")
            members.append(ZipMember(name=name, surface_label=parts[0], file_name=parts[1], size=info.file_size))
            if len(members) > max_members:
                raise ValueError(f"zip holds more than {max_members} photos")
    if not members:
        raise ValueError("zip holds no photos in the Bark-Id layout <tree>_<frame>/<photo>")
    return members


def extract_member(path: Path, member: ZipMember, target: Path, max_bytes: int) -> None:
    """Stream one checked member out of the zip to `target`: never more than its declared size nor
    `max_bytes`; ValueError when its data is longer, corrupt or fails its CRC."""
    limit = min(member.size, max_bytes)
    written = 0
    try:
        with zipfile.ZipFile(path) as archive, archive.open(member.name) as source, open(target, "wb") as sink:
            while chunk := source.read(min(1024 * 1024, limit - written + 1)):
                written += len(chunk)
                if written > limit:
                    raise ValueError(f"zip member {member.name!r} is larger than its header says")
                sink.write(chunk)
    except (zipfile.BadZipFile, EOFError, zlib.error) as exc:
        raise ValueError(f"zip member {member.name!r} is corrupt ({exc})") from None
