"""A full disk told apart from other write errors, so the service can answer 507 honestly.

ENOSPC / EDQUOT from a file write (photo, index, sidecar), SQLite's "database or disk is full"
(SQLITE_FULL) and PostgreSQL's disk_full (SQLSTATE 53100), however SQLAlchemy wraps them, all
become `StorageFull`. The write that hit it has been rolled back or its temporary file removed
by then; once space is freed the same write succeeds.
"""

from __future__ import annotations

import errno
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager

from indexer.serving.errors import StorageFull

FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
SQLITE_FULL_MESSAGE = "database or disk is full"
POSTGRES_DISK_FULL = "53100"


def is_storage_full(error: BaseException | None) -> bool:
    """Whether `error` (or what it wraps: `.orig`, the cause or context chain) is a full disk."""
    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, StorageFull):
            return True
        if isinstance(error, OSError) and error.errno in FULL_ERRNOS:
            return True
        if isinstance(error, sqlite3.OperationalError) and (
                getattr(error, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL
                or SQLITE_FULL_MESSAGE in str(error)):
            return True
        if POSTGRES_DISK_FULL in (getattr(error, "sqlstate", None), getattr(error, "pgcode", None)):
            return True
        error = getattr(error, "orig", None) or error.__cause__ or error.__context__
    return False


@contextmanager
def storage_full_guard(what: str) -> Iterator[None]:
    """Raise `StorageFull` ("... could not save `what`") for a full disk inside the block; other
    errors pass unchanged."""
    try:
        yield
    except StorageFull:
        raise
    except Exception as error:
        if is_storage_full(error):
            raise StorageFull(f"the data directory's disk is full: {what} was not saved") from error
        raise
