"""schemathesis hooks of `test_api_conformance.py` (loaded through SCHEMATHESIS_HOOKS).

An `Idempotency-Key` names one request: the same key with another body is refused (422
idempotency-key-reused), as its contract says. A generator reuses the schema's example key, or
short strings, for many different requests; each request it sends gets a fresh key instead, so that
the run tests the routes, not key reuse (which `tests/app` tests on its own).
"""

from __future__ import annotations

import base64
import binascii
import json
import uuid

import schemathesis

IDEMPOTENCY_KEY = "idempotency-key"


def _fresh_idempotency_key(case) -> None:
    """A new `Idempotency-Key` for this request, where it sends one."""
    for name in list(case.headers or {}):
        if name.lower() == IDEMPOTENCY_KEY:
            case.headers[name] = uuid.uuid4().hex


def _handed_out(cursor: object) -> bool:
    if not isinstance(cursor, str):
        return False
    try:
        body = json.loads(base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode())
    except (binascii.Error, ValueError, UnicodeDecodeError):
        return False
    return isinstance(body, dict) and isinstance(body.get("s"), str) and isinstance(body.get("p"), dict)


@schemathesis.hook
def before_call(ctx, case, **kwargs):
    _fresh_idempotency_key(case)
    query = case.query or {}
    if "cursor" in query and not _handed_out(query["cursor"]):
        del query["cursor"]
        case.query = query
