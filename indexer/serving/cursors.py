"""Opaque page cursors of the listing routes (`?cursor=...&limit=...`).

A cursor is the position after the last row of a page (e.g. `{"id": 41}`) plus the listing and
filters it was made for, as unpadded URL-safe base64 of compact JSON. Clients treat it as opaque;
a cursor that does not decode, or was made for another listing or other filters, is refused
(`BadCursor`) instead of paging through something else. Keyset positions, not offsets, so a page
never repeats or skips rows when rows are added meanwhile.
"""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import Mapping
from typing import Any

# Longest cursor accepted; anything longer is not one of ours.
MAX_CURSOR_CHARS = 512


class BadCursor(ValueError):
    """A cursor that is not one this listing handed out."""


def encode_cursor(scope: str, position: Mapping[str, Any]) -> str:
    """The cursor of `position` (JSON-able values) in the listing `scope` (its name and filters)."""
    text = json.dumps({"s": scope, "p": dict(position)}, separators=(",", ":"), sort_keys=True)
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


def decode_cursor(cursor: str, scope: str) -> dict[str, Any]:
    """The position in a cursor made by `encode_cursor(scope, ...)`; BadCursor otherwise."""
    if not cursor or len(cursor) > MAX_CURSOR_CHARS:
        raise BadCursor("the cursor is not one this listing handed out")
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        body = json.loads(raw.decode())
    except (binascii.Error, ValueError, UnicodeDecodeError):
        raise BadCursor("the cursor is not one this listing handed out") from None
    if not isinstance(body, dict) or not isinstance(body.get("p"), dict):
        raise BadCursor("the cursor is not one this listing handed out")
    if body.get("s") != scope:
        raise BadCursor("the cursor was made for another listing or other filters; start again without it")
    return body["p"]


def id_after(cursor: str | None, scope: str, max_id: int) -> int | None:
    """The row id a keyset page starts after (None without a cursor): an integer 1 … `max_id`."""
    if cursor is None:
        return None
    position = decode_cursor(cursor, scope)
    after = position.get("id")
    if isinstance(after, bool) or not isinstance(after, int) or not 1 <= after <= max_id:
        raise BadCursor("the cursor is not one this listing handed out")
    return after
