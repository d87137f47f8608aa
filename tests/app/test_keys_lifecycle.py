"""The life of an API key against the real service: a revoked or expired key is refused (401) on
its next request, a lookup key reads but may not identify or write (403), an identify key keeps
its rights, and the last use is recorded at most once a minute. Then `barkid keys` itself."""

from __future__ import annotations

import time
from datetime import timedelta

import numpy as np
import pytest
from sqlalchemy import select

from app import keys_cli
from app.keys_cli import create_key
from app.settings import Settings
from indexer.core.imageio import encode_jpeg
from indexer.store.database import Store
from indexer.store.keys import as_utc, hash_api_key
from indexer.store.schema import ApiKey, utcnow
from tests.app.conftest import DATABASE_ENGINES

# The server tests run on SQLite and on PostgreSQL (`-k postgres`).
on_both = pytest.mark.parametrize("database_engine", DATABASE_ENGINES, indirect=True, scope="module")


@pytest.fixture(scope="module")
def settings(prepared, service_database_url) -> Settings:
    """Settings of the module's server database (for `barkid keys` and direct reads)."""
    extra = {"database_url": service_database_url} if service_database_url else {}
    return Settings(data_dir=prepared.data_dir, **extra)


def key_row(settings: Settings, key: str) -> ApiKey:
    store = Store(settings.resolved_database_url, settings.data_dir)
    try:
        with store.sessionmaker() as session:
            row = session.scalars(select(ApiKey).where(ApiKey.key_hash == hash_api_key(key))).one()
            session.expunge(row)
            return row
    finally:
        store.dispose()


def photo() -> bytes:
    return encode_jpeg(np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8))


@on_both
def test_a_revoked_key_is_refused_on_its_next_request(server, settings, capsys):
    key = create_key(settings, "identify", "field app")
    key_id = key_row(settings, key).id
    with server.client(key) as client:
        assert client.get("/v1/trees").status_code == 200
        assert keys_cli.cli(["revoke", str(key_id), *settings_args(settings)]) == 0
        refused = client.get("/v1/trees")
    assert refused.status_code == 401, refused.text
    assert "revoked" in refused.text
    assert refused.headers["www-authenticate"] == "X-API-Key"
    assert f"revoked key {key_id}" in capsys.readouterr().err


@on_both
def test_an_expired_key_is_refused_from_its_expiry_on(server, settings):
    key = create_key(settings, "identify", "short-lived", expires_at=utcnow() + timedelta(seconds=3))
    with server.client(key) as client:
        assert client.get("/v1/trees").status_code == 200
        time.sleep(max(0.0, (as_utc(key_row(settings, key).expires_at) - utcnow()).total_seconds()) + 0.2)
        refused = client.get("/v1/trees")
        identify = client.post("/v1/identify", files={"photo": ("p.jpg", photo(), "image/jpeg")})
    assert refused.status_code == identify.status_code == 401, refused.text
    assert "expired" in refused.text and "expired" in identify.text


@on_both
def test_a_lookup_key_reads_but_cannot_identify_or_write(server, keys, settings):
    lookup = create_key(settings, "lookup", "dashboard")
    with server.client(keys.enroll) as client:
        tree = client.post("/v1/trees", json={"external_ref": "LOOKUP-tree-1"})
    assert tree.status_code == 201, tree.text
    tree_id = tree.json()["id"]
    with server.client(lookup) as client:
        listing = client.get("/v1/trees")
        one = client.get(f"/v1/trees/{tree_id}")
        refused = {
            "identify": client.post("/v1/identify", files={"photo": ("p.jpg", photo(), "image/jpeg")}),
            "create tree": client.post("/v1/trees", json={"external_ref": "LOOKUP-tree-2"}),
            "delete tree": client.delete(f"/v1/trees/{tree_id}"),
            "enrollment job": client.get("/v1/enrollments/1"),
        }
    assert listing.status_code == 200 and any(t["id"] == tree_id for t in listing.json()["trees"])
    assert one.status_code == 200 and one.json()["external_ref"] == "LOOKUP-tree-1"
    for what, answer in refused.items():
        assert answer.status_code == 403, (what, answer.text)
        assert "lookup" in answer.text, what
    with server.client(keys.admin) as client:
        assert client.get(f"/v1/trees/{tree_id}").status_code == 200  # not deleted
        assert client.get("/v1/trees", params={"external_ref": "LOOKUP-tree-2"}).json()["trees"] == []


@on_both
def test_an_identify_key_keeps_every_right_it_had(server, keys):
    with server.client(keys.identify) as client:
        assert client.get("/v1/trees").status_code == 200
        identify = client.post("/v1/identify", files={"photo": ("p.jpg", photo(), "image/jpeg")})
        create = client.post("/v1/trees", json={"external_ref": "NOT-ALLOWED"})
    assert identify.status_code == 200, identify.text
    assert create.status_code == 403


@on_both
def test_the_last_use_is_recorded_once_a_minute_not_on_every_request(server, settings, capsys):
    key = create_key(settings, "lookup", "audit")
    assert key_row(settings, key).last_used_at is None
    before = utcnow()
    with server.client(key) as client:
        assert client.get("/v1/trees").status_code == 200
        first = as_utc(key_row(settings, key).last_used_at)
        for _ in range(3):
            assert client.get("/v1/trees").status_code == 200
    assert first is not None and before - timedelta(seconds=1) <= first <= utcnow()
    assert as_utc(key_row(settings, key).last_used_at) == first  # within the minute: not written again
    assert keys_cli.cli(["list", *settings_args(settings)]) == 0
    line = next(line for line in capsys.readouterr().out.splitlines() if line.endswith("audit"))
    assert "lookup" in line and "active" in line and f"{first:%Y-%m-%d %H:%M}" in line


def settings_args(settings: Settings) -> list[str]:
    return ["--data-dir", str(settings.data_dir), "--database-url", settings.resolved_database_url]


# ------------------------------------------------------------------ the command, without a server


def test_keys_create_with_an_expiry_and_list_show_it(tmp_path, capsys):
    assert keys_cli.cli(["create", "--role", "lookup", "--expires-in", "90d", "--data-dir", str(tmp_path)]) == 0
    key = capsys.readouterr().out.strip()
    settings = Settings(data_dir=tmp_path)
    expires = as_utc(key_row(settings, key).expires_at)
    assert abs(expires - (utcnow() + timedelta(days=90))) < timedelta(minutes=1)
    assert keys_cli.cli(["create", "--role", "admin", "--expires-at", "2031-05-01T12:00+02:00",
                         "--data-dir", str(tmp_path)]) == 0
    admin = capsys.readouterr().out.strip()
    assert f"{as_utc(key_row(settings, admin).expires_at):%Y-%m-%d %H:%M}" == "2031-05-01 10:00"
    assert keys_cli.cli(["list", "--data-dir", str(tmp_path)]) == 0
    header, *lines = capsys.readouterr().out.splitlines()
    assert header.split() == ["id", "role", "state", "created", "expires", "last", "used", "revoked", "label"]
    assert len(lines) == 2 and "2031-05-01 10:00" in lines[1] and key not in "".join(lines)


@pytest.mark.parametrize("flags, message", [
    (["--expires-in", "90x"], "not a duration"),
    (["--expires-in", "0d"], "not a duration"),
    (["--expires-at", "next tuesday"], "not an ISO 8601"),
    (["--expires-at", "2020-01-01"], "not in the future"),
    (["--expires-in", "1d", "--expires-at", "2031-01-01"], "not allowed with"),
])
def test_keys_create_refuses_a_bad_expiry_and_creates_nothing(tmp_path, capsys, flags, message):
    with pytest.raises(SystemExit) as exit_info:
        keys_cli.cli(["create", "--role", "identify", *flags, "--data-dir", str(tmp_path)])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert keys_cli.cli(["list", "--data-dir", str(tmp_path)]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 1  # the header only


def test_keys_revoke_of_an_unknown_or_revoked_key(tmp_path, capsys):
    assert keys_cli.cli(["revoke", "7", "--data-dir", str(tmp_path)]) == 1
    assert "no API key with id 7" in capsys.readouterr().err
    create_key(Settings(data_dir=tmp_path), "enroll", "operator")
    assert keys_cli.cli(["revoke", "1", "--data-dir", str(tmp_path)]) == 0
    assert keys_cli.cli(["revoke", "1", "--data-dir", str(tmp_path)]) == 0
    assert "already revoked" in capsys.readouterr().err
    assert keys_cli.cli(["list", "--data-dir", str(tmp_path)]) == 0
    assert "revoked" in capsys.readouterr().out.splitlines()[1]
    with pytest.raises(SystemExit) as exit_info:
        keys_cli.cli(["revoke", "one", "--data-dir", str(tmp_path)])
    assert exit_info.value.code == 2
