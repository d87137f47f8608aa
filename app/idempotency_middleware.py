"""`Idempotency-Key` on every POST (the IETF httpapi idempotency-key draft, as Stripe serves it): a
client that did not get the answer to a write sends it again with the same key and gets the first
answer, `Idempotent-Replayed: true`, instead of a second write.

An ASGI middleware, inside the key and body-size checks: the body is received once, hashed while it
is spooled (`SPOOL_IN_MEMORY` in memory, the rest on disk), and handed to the route from the spool.
The fingerprint is sha256(method, path and query, API key id, the body's digest). A multipart body's
digest is that of its parts (each part's name, file name and sha256 of its bytes, in order), read by
python-multipart's streaming parser as the bytes arrive: a client that builds the retry again gets
another random boundary, and it is still the same request. Then
`indexer.store.idempotency.claim` says whether to carry the request out (recorded in flight), to
replay the stored answer, or to refuse: 422 `idempotency-key-reused` (same key, other request) or
409 `idempotency-key-in-flight` with Retry-After (the first is still running). The answer of a
carried-out request is committed before it is sent; a 5xx or a crash forgets the key, so a retry
carries the request out again. A route whose write commits in one transaction stores its answer
in it (`held_claim(scope)` names the key, `stored_headers` what is kept of the answer's headers):
a crash right after that commit leaves the answer to replay, not a write the retry would refuse
as a duplicate. Keys are kept `idempotency_ttl_s` (24 h by default).
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from collections.abc import Callable
from datetime import timedelta
from typing import Any

from fastapi.exceptions import RequestValidationError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.problems import (
    PROBLEM_MEDIA_TYPE,
    PROBLEMS,
    ApiError,
    IdempotencyKeyInFlight,
    IdempotencyKeyReused,
    ProblemType,
    problem_body,
    problem_headers,
)
from app.security import API_KEY_HEADER
from indexer.store.database import Store
from indexer.store.idempotency import Claimed, InFlight, Replay, Reused, claim, complete, release
from indexer.store.keys import lookup_api_key

HEADER = "Idempotency-Key"
REPLAYED_HEADER = "Idempotent-Replayed"
MAX_KEY_LENGTH = 255
SPOOL_IN_MEMORY = 1024 * 1024
CHUNK = 64 * 1024
# Headers of a stored answer that are not replayed (the server sets them anew).
NOT_REPLAYED = {"date", "server", "connection"}


# Where `_carry_out` puts (API key id, Idempotency-Key) in the request's scope for the route.
CLAIM_SCOPE_KEY = "barkid.idempotency_claim"


def held_claim(scope: Scope) -> tuple[int, str] | None:
    """(API key id, Idempotency-Key) of the claim this request carries out; None without a key."""
    return scope.get(CLAIM_SCOPE_KEY)


def stored_headers(raw_headers: list[tuple[bytes, bytes]]) -> dict[str, str]:
    """The headers of an answer that are stored to be replayed."""
    return {k.decode("latin-1"): v.decode("latin-1") for k, v in raw_headers
            if k.decode("latin-1").lower() not in NOT_REPLAYED}


def _key_problem(key: str) -> str | None:
    """Why `key` is not a usable Idempotency-Key (None: it is)."""
    if not key:
        return "the Idempotency-Key header is empty"
    if len(key) > MAX_KEY_LENGTH:
        return f"the Idempotency-Key header is longer than {MAX_KEY_LENGTH} characters"
    if not all(" " <= c <= "~" for c in key):
        return "the Idempotency-Key header must be printable ASCII"
    return None


def fingerprint(method: str, path: str, query: bytes, key_id: int, body_sha256: bytes) -> str:
    """sha256 hex of what makes two requests the same request."""
    digest = hashlib.sha256()
    for part in (method.encode(), path.encode(), query, str(key_id).encode()):
        digest.update(len(part).to_bytes(8, "big") + part)
    digest.update(body_sha256)
    return digest.hexdigest()


class IdempotencyMiddleware:
    """Replay the answers of POSTs sent again with the same `Idempotency-Key` (see the module).

    `store_of()` is the open store (None before start-up: the request goes on and its route answers
    503); `ttl_s` how long answers are kept, `lease_s` how long an unanswered first request blocks
    its key (longer than any request runs). `on_reject(status)` counts the middleware's own answers.
    """

    def __init__(self, app: ASGIApp, store_of: Callable[[], Store | None], ttl_s: float, lease_s: float,
                 on_reject: Callable[[int], None] | None = None) -> None:
        self.app = app
        self.store_of = store_of
        self.ttl = timedelta(seconds=ttl_s)
        self.lease = timedelta(seconds=lease_s)
        self.on_reject = on_reject

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "POST":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        key = headers.get(HEADER)
        store = self.store_of()
        if key is None or store is None:
            await self.app(scope, receive, send)
            return
        if (why := _key_problem(key)) is not None:
            kind = "string_too_long" if len(key) > MAX_KEY_LENGTH else "value_error"
            errors = [{"loc": ["header", HEADER], "msg": why, "type": kind}]
            await self._problem(send, scope, PROBLEMS[RequestValidationError],
                                f"invalid request: {HEADER}: {why}", {"errors": errors})
            return
        key_id = await run_in_threadpool(_key_id, store, headers.get(API_KEY_HEADER))
        if key_id is None:  # no valid key: the route answers 401
            await self.app(scope, receive, send)
            return
        with tempfile.SpooledTemporaryFile(max_size=SPOOL_IN_MEMORY) as spool:
            body_sha256 = await _spool_body(receive, spool, headers.get("content-type", ""))
            if body_sha256 is None:  # the client went away before the body was complete
                return
            request_print = fingerprint(scope["method"], scope["path"], scope.get("query_string", b""), key_id,
                                        body_sha256)
            outcome = await run_in_threadpool(claim, store, key_id, key, request_print, ttl=self.ttl,
                                              lease=self.lease)
            if isinstance(outcome, Reused):
                await self._error(send, scope, IdempotencyKeyReused(
                    f"the {HEADER} {key!r} was used for another request (method, path or body); "
                    "send a new key for a new request"))
            elif isinstance(outcome, InFlight):
                await self._error(send, scope, IdempotencyKeyInFlight(
                    f"the first request with the {HEADER} {key!r} is still running; send it again later",
                    retry_after_s=outcome.retry_after_s))
            elif isinstance(outcome, Replay):
                await _send_stored(send, outcome)
            elif isinstance(outcome, Claimed):
                spool.seek(0)
                await self._carry_out(scope, _replaying(spool, receive), send, store, key_id, key)

    async def _carry_out(self, scope: Scope, receive: Receive, send: Send, store: Store, key_id: int,
                         key: str) -> None:
        """Run the route; store its answer (a 5xx or a crash: forget the key) before sending it."""
        start: Message | None = None
        body: list[bytes] = []

        async def capture(message: Message) -> None:
            nonlocal start
            if message["type"] == "http.response.start":
                start = message
                return
            if message["type"] != "http.response.body" or start is None:
                await send(message)
                return
            body.append(message.get("body", b""))
            if message.get("more_body", False):
                return
            status = int(start["status"])
            content = b"".join(body)
            if status >= 500:
                await run_in_threadpool(release, store, key_id, key)
            else:
                await run_in_threadpool(complete, store, key_id, key, status, stored_headers(start.get("headers", [])),
                                        content)
            await send(start)
            await send({"type": "http.response.body", "body": content})

        scope[CLAIM_SCOPE_KEY] = (key_id, key)
        try:
            await self.app(scope, receive, capture)
        except BaseException:
            await run_in_threadpool(release, store, key_id, key)
            raise

    async def _error(self, send: Send, scope: Scope, exc: ApiError) -> None:
        kind = PROBLEMS[type(exc)]
        await self._problem(send, scope, kind, exc.detail, exc.extensions)

    async def _problem(self, send: Send, scope: Scope, kind: ProblemType, detail: str,
                       extensions: dict[str, Any]) -> None:
        if self.on_reject is not None:
            self.on_reject(kind.status)
        content = json.dumps(problem_body(kind, detail, scope["path"], **extensions)).encode()
        headers = [(b"content-type", PROBLEM_MEDIA_TYPE.encode()), (b"content-length", str(len(content)).encode()),
                   *((k.lower().encode("latin-1"), v.encode("latin-1"))
                     for k, v in problem_headers(extensions).items())]
        await send({"type": "http.response.start", "status": kind.status, "headers": headers})
        await send({"type": "http.response.body", "body": content})


def _key_id(store: Store, api_key: str | None) -> int | None:
    if not api_key:
        return None
    with store.sessionmaker() as session:
        row = lookup_api_key(session, api_key)
        return None if row is None else int(row.id)


class _PartsDigest:
    """The digest of a multipart body by its parts, fed chunk by chunk: sha256 over each part's
    Content-Disposition parameters (name, file name) and the sha256 of its bytes. None after a
    body the parser refuses (then the raw bytes count)."""

    def __init__(self, boundary: bytes) -> None:
        self.digest = hashlib.sha256()
        self.failed = False
        self._field = b""
        self._value = b""
        self._disposition = b""
        self._part = hashlib.sha256()
        self.parser = MultipartParser(boundary, {
            "on_part_begin": self._begin, "on_part_data": self._data, "on_part_end": self._end,
            "on_header_field": self._header_field, "on_header_value": self._header_value,
            "on_header_end": self._header_end,
        })

    def _begin(self) -> None:
        self._part, self._disposition = hashlib.sha256(), b""

    def _data(self, data: bytes, start: int, end: int) -> None:
        self._part.update(data[start:end])

    def _header_field(self, data: bytes, start: int, end: int) -> None:
        self._field += data[start:end]

    def _header_value(self, data: bytes, start: int, end: int) -> None:
        self._value += data[start:end]

    def _header_end(self) -> None:
        if self._field.lower() == b"content-disposition":
            self._disposition = self._value
        self._field, self._value = b"", b""

    def _end(self) -> None:
        _, options = parse_options_header(self._disposition)
        for name in (b"name", b"filename"):
            value = options.get(name, b"")
            self.digest.update(len(value).to_bytes(8, "big") + value)
        self.digest.update(self._part.digest())

    def feed(self, chunk: bytes) -> None:
        if not self.failed:
            try:
                self.parser.write(chunk)
            except Exception:  # not a readable form: its route answers that; the raw bytes count
                self.failed = True

    def result(self) -> bytes | None:
        return None if self.failed else b"multipart:" + self.digest.digest()


def _parts_digest(content_type: str) -> _PartsDigest | None:
    media_type, options = parse_options_header(content_type)
    boundary = options.get(b"boundary")
    return _PartsDigest(boundary) if media_type == b"multipart/form-data" and boundary else None


async def _spool_body(receive: Receive, spool: Any, content_type: str) -> bytes | None:
    """Receive the whole body into `spool`, hashing it on the way; its digest (that of its parts
    for a multipart body), None when the client went away first."""
    digest = hashlib.sha256()
    parts = _parts_digest(content_type)
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return None
        chunk = message.get("body", b"")
        if chunk:
            digest.update(chunk)
            if parts is not None:
                parts.feed(chunk)
            spool.write(chunk)
        if not message.get("more_body", False):
            by_parts = parts.result() if parts is not None else None
            return by_parts or b"raw:" + digest.digest()


def _replaying(spool: Any, receive: Receive) -> Receive:
    """A `receive` that hands out the spooled body, then waits on the client (disconnect)."""
    done = False

    async def replay() -> Message:
        nonlocal done
        if done:
            return await receive()
        chunk = spool.read(CHUNK)
        more = bool(chunk) and spool.tell() < _size(spool)
        if not more:
            done = True
        return {"type": "http.request", "body": chunk, "more_body": more}

    return replay


def _size(spool: Any) -> int:
    position = spool.tell()
    spool.seek(0, 2)
    size = spool.tell()
    spool.seek(position)
    return size


async def _send_stored(send: Send, replay: Replay) -> None:
    headers = [(k.encode("latin-1"), v.encode("latin-1")) for k, v in replay.headers.items()]
    headers.append((REPLAYED_HEADER.lower().encode(), b"true"))
    await send({"type": "http.response.start", "status": replay.status, "headers": headers})
    await send({"type": "http.response.body", "body": replay.body})


def document_idempotency(schema: dict[str, Any]) -> None:
    """Add the optional `Idempotency-Key` header to every POST of an OpenAPI document, and the
    `Idempotent-Replayed` header to its 2xx answers."""
    parameter = {
        "name": HEADER, "in": "header", "required": False,
        "description": "Any unique string (a UUID v4) per write: sent again with the same request, the first "
                       "answer is replayed (header Idempotent-Replayed: true) and nothing is written twice. "
                       "Kept 24 h per API key. Another request with the same key: 422 idempotency-key-reused; "
                       "while the first runs: 409 idempotency-key-in-flight.",
        "schema": {"type": "string", "minLength": 1, "maxLength": MAX_KEY_LENGTH, "pattern": "^[ -~]+$"},
        "example": "7f6d2c1e-5b4a-4e8f-9c3d-2a1b0e9f8d7c",
    }
    replayed = {"description": "true when this is the stored answer of an earlier request with the same "
                               "Idempotency-Key", "schema": {"type": "string", "enum": ["true"]}}
    for path_item in schema.get("paths", {}).values():
        operation = path_item.get("post")
        if operation is None:
            continue
        operation.setdefault("parameters", []).append(parameter)
        for status, response in operation.get("responses", {}).items():
            if status.startswith("2"):
                response.setdefault("headers", {})[REPLAYED_HEADER] = replayed
