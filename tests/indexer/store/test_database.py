"""The database: Alembic creates the schema, the SQLite connection settings hold, constraints
and cascades work, the default database is one SQLite file under the data dir. Real SQLite files."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import inspect, select, text
from sqlalchemy.exc import IntegrityError

from indexer.store.blobs import encode_descriptors, encode_keypoints
from indexer.store.database import Store, default_database_url, default_index_path, upgrade_database
from indexer.store.keys import create_api_key, find_api_key
from tests.indexer.store.conftest import add_tree_surface
from indexer.store.schema import ApiKey, Base, ImageRecord, SignatureRecord, Surface, Tree

EXPECTED_TABLES = {
    "trees", "surfaces", "images", "signatures", "vocabularies", "models", "api_keys",
    "enrollment_jobs", "enrollment_items", "identification_log", "settings",
}


@pytest.fixture
def store(tmp_path) -> Store:
    s = Store(f"sqlite:///{tmp_path / 'db' / 'barkid.sqlite'}", tmp_path)
    yield s
    s.dispose()


def test_migrations_create_every_table_at_head(store):
    tables = set(inspect(store.engine).get_table_names())
    assert EXPECTED_TABLES <= tables
    with store.engine.connect() as connection:
        version = connection.execute(text("SELECT version_num FROM alembic_version")).scalar_one()
    assert version == "0001"


def test_migrated_schema_matches_the_models(store):
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    with store.engine.connect() as connection:
        differences = compare_metadata(MigrationContext.configure(connection), Base.metadata)
    assert differences == []


def test_upgrade_twice_is_harmless(store):
    upgrade_database(store.url)
    assert EXPECTED_TABLES <= set(inspect(store.engine).get_table_names())


def test_sqlite_connections_have_wal_full_sync_and_foreign_keys(store):
    with store.engine.connect() as connection:
        assert connection.execute(text("PRAGMA journal_mode")).scalar_one() == "wal"
        assert connection.execute(text("PRAGMA synchronous")).scalar_one() == 2  # FULL
        assert connection.execute(text("PRAGMA foreign_keys")).scalar_one() == 1


def test_foreign_keys_are_enforced(store):
    with pytest.raises(IntegrityError):
        with store.session() as session:
            session.add(Surface(tree_id=12345, label="orphan"))
    with store.session() as session:
        assert session.scalars(select(Surface)).all() == []


def test_unique_photo_per_surface_and_unique_external_ref(store):
    with store.session() as session:
        tree, surface = add_tree_surface(session, "EL-tree-1", "EL-tree-1_frame-1")
        session.add(ImageRecord(surface_id=surface.id, sha256="a" * 64, width=1, height=1, bytes=1))
    with pytest.raises(IntegrityError), store.session() as session:
        session.add(ImageRecord(surface_id=surface.id, sha256="a" * 64, width=1, height=1, bytes=1))
    with pytest.raises(IntegrityError), store.session() as session:
        session.add(Tree(external_ref="EL-tree-1"))


def test_deleting_a_tree_cascades_to_surfaces_images_and_signatures(store):
    with store.session() as session:
        tree, surface = add_tree_surface(session, "RP-tree-2", "RP-tree-2_frame-1",
                                         latitude=46.8, longitude=-71.2, metadata_={"dbh_cm": 31})
        image = ImageRecord(surface_id=surface.id, sha256="b" * 64, width=10, height=10, bytes=100)
        session.add(image)
        session.flush()
        rows, cols, dtype, blob = encode_descriptors(np.zeros((2, 128), np.float32))
        session.add(SignatureRecord(image_id=image.id, descriptor_model="sift:test", n=2,
                                    keypoints=encode_keypoints(np.zeros((2, 4))), descriptor_rows=rows,
                                    descriptor_cols=cols, descriptor_dtype=dtype, descriptors=blob))
    with store.session() as session:
        assert session.get(Tree, tree.id).metadata_ == {"dbh_cm": 31}
        session.execute(Tree.__table__.delete().where(Tree.id == tree.id))
    with store.session() as session:
        assert session.scalars(select(Surface)).all() == []
        assert session.scalars(select(ImageRecord)).all() == []
        assert session.scalars(select(SignatureRecord)).all() == []


def test_api_keys_are_stored_hashed(store):
    with store.session() as session:
        key, row = create_api_key(session, "enroll", "operator")
    with store.session() as session:
        stored = session.scalars(select(ApiKey)).one()
        assert key not in stored.key_hash and len(stored.key_hash) == 64
        assert find_api_key(session, key).role == "enroll"
        assert find_api_key(session, key + "x") is None
    with pytest.raises(ValueError, match="unknown role"), store.session() as session:
        create_api_key(session, "root")


def test_settings_and_index_generation(store):
    assert store.index_generation() == 0
    with store.session() as session:
        assert store.bump_index_generation(session) == 1
    store.set_setting("threshold", 17.0)
    assert store.get_json_setting("threshold") == 17.0
    assert store.index_generation() == 1


def test_index_file_lives_beside_the_sqlite_file(tmp_path):
    url = f"sqlite:///{tmp_path / 'x' / 'barkid.sqlite'}"
    assert default_index_path(url) == tmp_path / "x" / "barkid.bow.faiss"
    assert default_index_path("postgresql://u@h/db", tmp_path) == tmp_path / "barkid.bow.faiss"


def test_the_default_database_is_an_absolute_sqlite_file_in_the_data_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert default_database_url("data") == f"sqlite:///{tmp_path / 'data' / 'barkid.sqlite'}"
    store = Store(data_dir=tmp_path / "d")
    assert store.url == default_database_url(tmp_path / "d")
    assert (tmp_path / "d" / "barkid.sqlite").is_file()
    store.dispose()
