"""API keys in the `X-API-Key` header, and the role ladder identify < enroll < admin.

Keys are generated and stored (SHA-256 only) by `indexer.store.database.create_api_key`; this module decides
who may do what: a missing or unknown key is 401, a known key with too low a role is 403.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from fastapi import HTTPException
from sqlalchemy.orm import Session

from indexer.store.keys import create_api_key, find_api_key, hash_api_key
from indexer.store.schema import ApiKey

API_KEY_HEADER = "X-API-Key"

__all__ = ["API_KEY_HEADER", "Caller", "Role", "authenticate", "create_api_key", "hash_api_key"]


class Role(IntEnum):
    """What a key may do; a higher role may do everything a lower one may."""

    identify = 1  # field apps: identify photos, read trees, surfaces and images
    enroll = 2  # operators: create trees, surfaces, images and bulk enrollments
    admin = 3  # deletes, and everything else

    @classmethod
    def parse(cls, name: str) -> Role:
        """The role called `name`; ValueError listing the valid names otherwise."""
        try:
            return cls[name]
        except KeyError:
            raise ValueError(f"unknown role {name!r}; valid roles: {', '.join(r.name for r in cls)}") from None


@dataclass(frozen=True)
class Caller:
    """The authenticated key of a request (its row id for the logs, and its role)."""

    key_id: int
    role: Role
    label: str | None


def authenticate(session: Session, key: str | None, needed: Role) -> Caller:
    """The caller of `key` if its role is at least `needed`; HTTPException 401 / 403 otherwise."""
    challenge = {"WWW-Authenticate": API_KEY_HEADER}
    if not key:
        raise HTTPException(401, f"missing API key: send it in the {API_KEY_HEADER} header", headers=challenge)
    row: ApiKey | None = find_api_key(session, key)
    if row is None:
        raise HTTPException(401, "unknown or revoked API key", headers=challenge)
    role = Role.parse(row.role)
    if role < needed:
        raise HTTPException(
            403, f"this endpoint needs a key with role {needed.name} or higher; this key is {role.name}"
        )
    return Caller(key_id=row.id, role=role, label=row.label)
