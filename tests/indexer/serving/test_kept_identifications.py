"""Kept query photos: written durably under the data dir, removed once their retention ends, a
file shared with a row kept longer stays."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

import pytest

from indexer.serving.kept_identifications import expiry, keep_query_photo, purge_expired_photos
from indexer.store.database import Store
from indexer.store.schema import IdentificationLog


@pytest.fixture
def store(tmp_path):
    store = Store(f"sqlite:///{tmp_path / 'barkid.sqlite'}", tmp_path)
    yield store
    store.dispose()


def _row(store: Store, path: str, expires: datetime) -> int:
    with store.session() as session:
        row = IdentificationLog(key_id=None, result={"candidates": [{"image_id": 1, "matches": [[1, 2, 3, 4]]}]},
                                novel=True, latency_ms=1.0,
                                photo_path=path, photo_expires_at=expires)
        session.add(row)
        session.flush()
        return row.id


def test_expired_query_photos_are_removed_and_a_shared_file_kept_longer_stays(store):
    now = datetime.now(timezone.utc)
    old = keep_query_photo(store, b"old photo bytes", "a.jpg")
    shared = keep_query_photo(store, b"shared photo bytes", "b.JPG")
    assert old.startswith("identifications/") and old.endswith(".jpg") and shared.endswith(".jpg")
    expired = _row(store, old, now - timedelta(days=1))
    shared_expired = _row(store, shared, now - timedelta(hours=1))
    shared_kept = _row(store, shared, expiry(30, now))
    assert purge_expired_photos(store, now=now) == 2
    assert not (store.data_dir / old).exists() and (store.data_dir / shared).read_bytes() == b"shared photo bytes"
    with store.sessionmaker() as session:
        assert session.get(IdentificationLog, expired).photo_path is None
        assert session.get(IdentificationLog, expired).result == {"candidates": [{"image_id": 1}]}
        assert session.get(IdentificationLog, shared_kept).result["candidates"][0]["matches"] == [[1, 2, 3, 4]]
        assert session.get(IdentificationLog, shared_expired).photo_expires_at is None
        assert session.get(IdentificationLog, shared_kept).photo_path == shared
    assert purge_expired_photos(store, now=now) == 0
    assert purge_expired_photos(store, now=now + timedelta(days=31)) == 1
    assert not (store.data_dir / shared).exists()
