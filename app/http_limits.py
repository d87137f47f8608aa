"""How much and how slowly a client may send: the request line and headers are bounded in bytes
and in fields (431), and in time (408), at the HTTP parser, before any middleware or route runs;
each part of a body must arrive within `body_timeout_s` of the one before, and the body at
`min_body_rate` on average after its first `body_timeout_s` (408).

`barkid serve` runs uvicorn with `bounded_h11(settings)`, uvicorn's h11 protocol with these bounds
(uvicorn's httptools parser has no header limit). Its answers are problem documents written
straight to the socket, then the connection is closed.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from http import HTTPStatus
from typing import Any

import h11
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol

from app.problems import (
    PROBLEM_MEDIA_TYPE,
    ApiError,
    BadRequest,
    HeadersTooLarge,
    RequestTimedOut,
    problem_body,
    problem_of,
)
from app.settings import Settings
from app.uploads import send_problem


class _BoundedConnection(h11.Connection):
    """h11's server connection with a cap on header fields; it tells its protocol when a request's
    head is complete, and keeps the error that refused a request (for the answer's status)."""

    def __init__(self, limits: Settings, on_head: Callable[[], None]) -> None:
        super().__init__(h11.SERVER, max_incomplete_event_size=limits.max_header_bytes)
        self.max_header_count = limits.max_header_count
        self.max_header_bytes = limits.max_header_bytes
        self.on_head = on_head
        self.refusal: h11.RemoteProtocolError | None = None

    def next_event(self) -> Any:
        try:
            event = super().next_event()
        except h11.RemoteProtocolError as error:
            self.refusal = error
            raise
        if isinstance(event, h11.Request):
            self.on_head()
            # h11 bounds only a head that arrives in parts: one that came whole is measured here.
            size = len(event.method) + len(event.target) + sum(len(n) + len(v) + 4 for n, v in event.headers)
            if len(event.headers) > self.max_header_count or size > self.max_header_bytes:
                self.refusal = h11.RemoteProtocolError(
                    f"{len(event.headers)} header fields, about {size} bytes", error_status_hint=431)
                raise self.refusal
        return event


# A body cut off is not read to its end: the connection cannot carry another request.
CLOSE = {"Connection": "close"}
# Seconds a refused connection stays open, its input read and dropped, after the answer.
LINGER_S = 2.0


def raw_problem(exc: ApiError, instance: str = "/") -> bytes:
    """A whole HTTP/1.1 answer (problem document, `Connection: close`) for a request that never
    reached the app."""
    kind, detail, extensions = problem_of(exc)
    body = json.dumps(problem_body(kind, detail, instance, **extensions)).encode()
    head = (f"HTTP/1.1 {kind.status} {HTTPStatus(kind.status).phrase}\r\nContent-Type: {PROBLEM_MEDIA_TYPE}\r\n"
            f"Content-Length: {len(body)}\r\nX-Content-Type-Options: nosniff\r\nConnection: close\r\n\r\n")
    return head.encode("latin-1", "replace") + body


def bounded_h11(limits: Settings) -> type[H11Protocol]:
    """uvicorn's h11 protocol class with the head limits of `limits` (`max_header_bytes`,
    `max_header_count`, `header_timeout_s`)."""

    class BoundedH11Protocol(H11Protocol):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self.conn = _BoundedConnection(limits, self._head_received)
            self._head_timer: asyncio.TimerHandle | None = None
            self._refused = False
            self._head_bytes = 0  # received since the head timer was armed

        def connection_made(self, transport: Any) -> None:
            super().connection_made(transport)
            self._arm_head_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._head_received()
            super().connection_lost(exc)

        def on_response_complete(self) -> None:
            self._arm_head_timer()  # before the next (maybe pipelined) request is parsed
            super().on_response_complete()

        def send_400_response(self, msg: str) -> None:
            refusal = self.conn.refusal
            if refusal is not None and refusal.error_status_hint == 431:
                self._answer(HeadersTooLarge(
                    f"the request line and headers are limited to {limits.max_header_bytes} bytes and "
                    f"{limits.max_header_count} fields ({refusal})", max_header_bytes=limits.max_header_bytes,
                    max_header_count=limits.max_header_count))
            else:
                self._answer(BadRequest(f"not a valid HTTP/1.1 request ({refusal or msg})"))

        def _arm_head_timer(self) -> None:
            self._head_received()
            self._head_bytes = 0
            self._head_timer = self.loop.call_later(limits.header_timeout_s, self._head_timed_out)

        def _head_received(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timed_out(self) -> None:
            """A head begun and not finished is answered 408; an idle connection is just closed
            (an answer there could be read as the answer to a request sent meanwhile)."""
            self._head_timer = None
            if self.transport.is_closing():
                return
            if self._head_bytes == 0 or self.conn.their_state is not h11.IDLE:
                self.transport.close()  # idle, or the rest of a body already answered
                return
            self._answer(RequestTimedOut(f"the request line and headers did not arrive within "
                                             f"{limits.header_timeout_s:g} s", timeout_s=limits.header_timeout_s))

        def data_received(self, data: bytes) -> None:
            if not self._refused:
                self._head_bytes += len(data)
                super().data_received(data)

        def _answer(self, exc: ApiError) -> None:
            """Write the problem, half-close, and discard what the client still sends for a
            moment: closing with unread bytes would reset the connection and lose the answer."""
            self._head_received()
            self._refused = True
            self.transport.write(raw_problem(exc))
            if self.transport.can_write_eof():
                self.transport.write_eof()
            self.loop.call_later(LINGER_S, self.transport.close)

    return BoundedH11Protocol


class BodyTimeoutMiddleware:
    """A 408 problem, before the route has answered, when the next part of a request body does
    not arrive within `timeout_s`, or when the body, after its first `timeout_s`, falls below
    `min_rate` bytes per second on average: a body sent a byte at a time holds no worker long."""

    def __init__(self, app: ASGIApp, timeout_s: float, min_rate: float,
                 on_reject: Callable[[int], None] | None = None) -> None:
        self.app = app
        self.timeout_s = timeout_s
        self.min_rate = min_rate
        self.on_reject = on_reject

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False
        body_done = False
        received = 0
        began = asyncio.get_running_loop().time()

        async def timed_receive() -> Message:
            nonlocal body_done, received
            if body_done:  # after the body only a disconnect can come: wait for it as long as it takes
                return await receive()
            try:  # asyncio.timeout, not wait_for: no task per part, so a body is read as promptly as before
                async with asyncio.timeout(self.timeout_s):
                    message = await receive()
            except TimeoutError:
                raise RequestTimedOut(f"the next part of the body did not arrive within {self.timeout_s:g} s",
                                      timeout_s=self.timeout_s, headers=CLOSE) from None
            body_done = message["type"] != "http.request" or not message.get("more_body", False)
            received += len(message.get("body", b""))
            late = asyncio.get_running_loop().time() - began - self.timeout_s
            if not body_done and late > 0 and received < self.min_rate * late:
                raise RequestTimedOut(f"the body arrives slower than {self.min_rate:g} bytes/s",
                                      timeout_s=self.timeout_s, min_body_rate=self.min_rate, headers=CLOSE)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, timed_receive, tracking_send)
        except RequestTimedOut as exc:  # raised outside FastAPI's handlers (a middleware spooling the body)
            if started:
                raise
            if self.on_reject is not None:
                self.on_reject(408)
            await send_problem(send, scope, exc)
