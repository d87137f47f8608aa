"""API keys: only the sha256 of a key is stored; a key is shown once, when it is created."""

from __future__ import annotations

import hashlib
import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session

from indexer.store.schema import ROLES, ApiKey

def hash_api_key(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def create_api_key(session: Session, role: str, label: str | None = None) -> tuple[str, ApiKey]:
    """A new random key for `role`; only its hash is stored. Returns (the key, its row)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; expected one of {ROLES}")
    key = "bk_" + secrets.token_urlsafe(32)
    row = ApiKey(key_hash=hash_api_key(key), role=role, label=label)
    session.add(row)
    session.flush()
    return key, row


def find_api_key(session: Session, key: str) -> ApiKey | None:
    """The active (not revoked) row of `key`, or None."""
    row = session.scalars(select(ApiKey).where(ApiKey.key_hash == hash_api_key(key))).first()
    if row is None or row.revoked is not None:
        return None
    return row
