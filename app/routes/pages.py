"""Cursor pages of every listing route: the cursor parameter, its scope, and the `Link` header.

A cursor is opaque to clients and bound to its list and filters (the codec is
`indexer.serving.cursors`); the next page is `next_cursor` in the body and
`Link: <same query, next cursor>; rel="next"` in the headers.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any
from urllib.parse import urlencode

from fastapi import Query, Request, Response

from app.problems import InvalidCursor
from app.schemas import MAX_ROW_ID
from indexer.serving.cursors import MAX_CURSOR_CHARS, BadCursor, encode_cursor, id_after

CURSOR = Query(max_length=MAX_CURSOR_CHARS, pattern=r"^[A-Za-z0-9_-]+$",
               description="`next_cursor` of the previous page (opaque); the first page without it")
LINK_HEADER = {"Link": {"description": 'The next page: `<URL>; rel="next"` (absent on the last page)',
                        "schema": {"type": "string"}}}


def cursor_scope(*parts: Any) -> str:
    """What a cursor is valid for: its list and filters (a cursor sent with other filters is refused)."""
    return hashlib.sha256(json.dumps(parts, default=str).encode()).hexdigest()[:16]


def read_cursor(cursor: str | None, scope: str) -> int | None:
    """The row id a page continues from (None: the first page); InvalidCursor (422) for a cursor
    this list did not hand out with these filters."""
    try:
        return id_after(cursor, scope, MAX_ROW_ID)
    except BadCursor as exc:
        raise InvalidCursor(str(exc)) from None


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
