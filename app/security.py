"""API keys in the `X-API-Key` header, and the role ladder lookup < identify < enroll < admin.

Keys are generated and stored (SHA-256 only) by `indexer.store.keys.create_api_key`; this module decides
who may do what: a missing, unknown, revoked or expired key is 401, a valid key with too low a role
is 403. The key's row is read on every request (a revoke holds from the next one on); its last use
is written at most once a minute (`indexer.store.keys.touch_api_key`).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from sqlalchemy.orm import Session

from app.problems import Forbidden, Unauthorized
from indexer.store.keys import create_api_key, hash_api_key, inactive_reason, lookup_api_key, touch_api_key
from indexer.store.schema import ApiKey

API_KEY_HEADER = "X-API-Key"

__all__ = ["API_KEY_HEADER", "Caller", "Role", "authenticate", "create_api_key", "hash_api_key"]


class Role(IntEnum):
    """What a key may do; a higher role may do everything a lower one may."""

    lookup = 1  # dashboards, audits: read trees, surfaces, images and matches (GET routes only)
    identify = 2  # field apps: identify photos, and what lookup may
    enroll = 3  # operators: create trees, surfaces, images and bulk enrollments
    admin = 4  # deletes, and everything else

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
    """The caller of `key` if its role is at least `needed`; `Unauthorized` (401) / `Forbidden` (403) otherwise."""
    challenge = {"WWW-Authenticate": API_KEY_HEADER}
    if not key:
        raise Unauthorized(f"missing API key: send it in the {API_KEY_HEADER} header", headers=challenge)
    row: ApiKey | None = lookup_api_key(session, key)
    if row is None:
        raise Unauthorized("unknown or revoked API key", headers=challenge)
    reason = inactive_reason(row)
    if reason is not None:
        raise Unauthorized(f"API key {row.id} was {reason}; ask for a new one", headers=challenge)
    role = Role.parse(row.role)
    if role < needed:
        raise Forbidden(
            f"this endpoint needs a key with role {needed.name} or higher; this key is {role.name}"
        )
    caller = Caller(key_id=row.id, role=role, label=row.label)
    touch_api_key(session, row)
    return caller
