"""Cursor pages of every listing route: the cursor parameter, its scope, and the `Link` header.

A cursor is the position after the last row of a page (`{"id": 41}`) plus the list and filters it
was made for, as unpadded URL-safe base64 of compact JSON. Clients treat it as opaque; one that does
not decode, or was made for another list or other filters, is refused (422 invalid-cursor) instead of
paging through something else. Keyset positions, not offsets, so a page never repeats or skips rows
when rows are added meanwhile. The next page is `next_cursor` in the body and
`Link: <same query, next cursor>; rel="next"` in the headers.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
from collections.abc import Mapping
from typing import Any
from urllib.parse import urlencode

from fastapi import Query, Request, Response

from app.problems import InvalidCursor
from app.schemas import MAX_ROW_ID

# Longest cursor accepted; anything longer is not one of ours.
MAX_CURSOR_CHARS = 512
NOT_OURS = "the cursor is not one this listing handed out"

CURSOR = Query(max_length=MAX_CURSOR_CHARS, pattern=r"^[A-Za-z0-9_-]+$",
               description="`next_cursor` of the previous page (opaque); the first page without it")
LINK_HEADER = {"Link": {"description": 'The next page: `<URL>; rel="next"` (absent on the last page)',
                        "schema": {"type": "string"}}}


def cursor_scope(*parts: Any) -> str:
    """What a cursor is valid for: its list and filters (a cursor sent with other filters is refused)."""
    return hashlib.sha256(json.dumps(parts, default=str).encode()).hexdigest()[:16]


def encode_cursor(scope: str, position: Mapping[str, Any]) -> str:
    """The cursor of `position` (JSON-able values) in the list `scope` (its name and filters)."""
    text = json.dumps({"s": scope, "p": dict(position)}, separators=(",", ":"), sort_keys=True)
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


def decode_cursor(cursor: str, scope: str) -> dict[str, Any]:
    """The position in a cursor made by `encode_cursor(scope, ...)`; InvalidCursor (422) otherwise."""
    if not cursor or len(cursor) > MAX_CURSOR_CHARS:
        raise InvalidCursor(NOT_OURS)
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        body = json.loads(raw.decode())
    except (binascii.Error, ValueError, UnicodeDecodeError):
        raise InvalidCursor(NOT_OURS) from None
    if not isinstance(body, dict) or not isinstance(body.get("p"), dict):
        raise InvalidCursor(NOT_OURS)
    if body.get("s") != scope:
        raise InvalidCursor("the cursor was made for another listing or other filters; start again without it")
    return body["p"]


def read_cursor(cursor: str | None, scope: str) -> int | None:
    """The row id a page continues from (None: the first page, 1 … MAX_ROW_ID otherwise);
    InvalidCursor (422) for a cursor this list did not hand out with these filters."""
    if cursor is None:
        return None
    after = decode_cursor(cursor, scope).get("id")
    if isinstance(after, bool) or not isinstance(after, int) or not 1 <= after <= MAX_ROW_ID:
        raise InvalidCursor(NOT_OURS)
    return after


def cursor_after(scope: str, last_id: int) -> str:
    """The cursor of the page after the row `last_id`."""
    return encode_cursor(scope, {"id": last_id})


def next_link(request: Request, cursor: str) -> str:
    """`<this path with the same query and `cursor`>; rel="next"` (an old `offset` is dropped)."""
    params = [(k, v) for k, v in request.query_params.multi_items() if k not in ("cursor", "offset")]
    return f'<{request.url.path}?{urlencode([*params, ("cursor", cursor)])}>; rel="next"'


def next_page(request: Request, response: Response, scope: str, last_id: int) -> str:
    """The cursor after the row `last_id`, also set as the answer's `Link` header."""
    cursor = cursor_after(scope, last_id)
    response.headers["Link"] = next_link(request, cursor)
    return cursor
