"""The database: Alembic creates the schema, the SQLite connection settings hold, constraints
and cascades work, the default database is one SQLite file under the data dir. Every test taking
`store` runs on a real SQLite file and on a real PostgreSQL database (`-k postgres`)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from alembic.script import ScriptDirectory
from sqlalchemy import inspect, select, text
from sqlalchemy.exc import IntegrityError

from indexer.store.blobs import encode_descriptors, encode_keypoints
from indexer.store.database import (
    Store,
    alembic_config,
    default_database_url,
    default_index_path,
    insert_if_absent,
    sqlite_path,
    upgrade_database,
)
from indexer.store.keys import create_api_key, find_api_key
from indexer.store.schema import (
    ApiKey,
    Base,
    IdentificationLog,
    ImageRecord,
    ModelRecord,
    SignatureRecord,
    Surface,
    Tree,
)
from tests.indexer.store.conftest import add_tree_surface

EXPECTED_TABLES = {
    "trees", "surfaces", "images", "signatures", "vocabularies", "models", "api_keys",
    "enrollment_jobs", "enrollment_items", "identification_log", "settings",
}


@pytest.fixture
def store(database_url, tmp_path) -> Store:
    s = Store(database_url, tmp_path)
    yield s
    s.dispose()


@pytest.fixture
def sqlite_store(tmp_path) -> Store:
    s = Store(f"sqlite:///{tmp_path / 'db' / 'barkid.sqlite'}", tmp_path)
    yield s
    s.dispose()


def test_migrations_create_every_table_at_head(store):
    tables = set(inspect(store.engine).get_table_names())
    assert EXPECTED_TABLES <= tables
    with store.engine.connect() as connection:
        versions = set(connection.execute(text("SELECT version_num FROM alembic_version")).scalars())
    assert versions == set(ScriptDirectory.from_config(alembic_config(store.url)).get_heads())


def test_migrated_schema_matches_the_models(store):
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    with store.engine.connect() as connection:
        differences = compare_metadata(MigrationContext.configure(connection), Base.metadata)
    assert differences == []


def test_upgrade_twice_is_harmless(store):
    upgrade_database(store.url)
    assert EXPECTED_TABLES <= set(inspect(store.engine).get_table_names())


def test_sqlite_connections_have_wal_full_sync_and_foreign_keys(sqlite_store):
    with sqlite_store.engine.connect() as connection:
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


def test_concurrent_writers_each_read_the_last_generation_and_bump_it_by_one(database_url, tmp_path):
    """Writers in parallel (threads, each its own connection, as processes would be): the locked
    read of a writer's transaction is the generation the previous writer committed."""
    import threading

    writers = 8
    stores = [Store(database_url, tmp_path, upgrade=i == 0) for i in range(writers)]
    seen: list[tuple[int, int]] = []
    start = threading.Barrier(writers)

    def write(store: Store) -> None:
        start.wait()
        with store.session() as session:
            previous = store.index_generation(session)
            generation = store.bump_index_generation(session)
        seen.append((previous, generation))

    threads = [threading.Thread(target=write, args=(s,)) for s in stores]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    for s in stores:
        s.dispose()
    assert sorted(seen) == [(i, i + 1) for i in range(writers)]


def test_a_row_inserted_if_absent_by_several_writers_at_once_exists_once(store):
    """Two servers starting on one database both register their descriptor model."""
    unique = [ModelRecord.name, ModelRecord.precision, ModelRecord.sha256]

    def register() -> None:
        with store.session() as session:
            insert_if_absent(session, ModelRecord, unique, name="sift", precision="none", sha256="opencv-x")

    with ThreadPoolExecutor(4) as pool:
        list(pool.map(lambda _: register(), range(8)))
    with store.session() as session:
        assert len(session.scalars(select(ModelRecord.id).where(ModelRecord.name == "sift")).all()) == 1


def test_settings_are_upserted_and_read_back_in_the_same_transaction(store):
    with store.session() as session:
        store.set_setting("threshold", 12.5, session)
        store.set_setting("threshold", 13.5, session)
        assert store.get_json_setting("threshold", session=session) == 13.5
        assert store.bump_index_generation(session) == 1
        assert store.index_generation(session) == 1
    assert store.get_json_setting("threshold") == 13.5


def test_binary_json_boolean_and_time_columns_round_trip(store):
    blob = bytes(range(256)) * 3  # every byte value, NUL included (bytea / BLOB)
    with store.session() as session:
        tree, surface = add_tree_surface(session, "EL-tree-7", "EL-tree-7_frame-1",
                                         metadata_={"dbh_cm": 31, "notes": ["ø", None]})
        image = ImageRecord(surface_id=surface.id, sha256="c" * 64, width=1, height=1, bytes=1)
        session.add(image)
        session.flush()
        session.add(SignatureRecord(image_id=image.id, descriptor_model="m", n=0, keypoints=blob,
                                    descriptor_rows=0, descriptor_cols=0, descriptor_dtype="uint8",
                                    descriptors=b"", bow=None))
        session.add(IdentificationLog(result={"novel": True}, novel=True, latency_ms=1.5))
        ids = (tree.id, surface.id, image.id)
    with store.session() as session:
        signature = session.scalars(select(SignatureRecord)).one()
        assert bytes(signature.keypoints) == blob and signature.descriptors == b"" and signature.bow is None
        assert session.get(Tree, ids[0]).metadata_ == {"dbh_cm": 31, "notes": ["ø", None]}
        log = session.scalars(select(IdentificationLog)).one()
        assert log.novel is True and log.result == {"novel": True}
        assert ids == tuple(sorted(ids)) and min(ids) >= 1  # autoincrement ids from 1


def test_ids_span_64_bits_as_the_api_ids_do(store):
    """The API takes ids up to 2**63 - 1: a lookup past 32 bits finds nothing rather than failing,
    and rows with such ids are stored (PostgreSQL's ids are BIGINT)."""
    big = 2**40
    with store.session() as session:
        session.add(Tree(id=big, external_ref="EL-tree-big"))
        session.flush()
        session.add(Surface(id=big + 1, tree_id=big, label="EL-tree-big_frame-1"))
    with store.session() as session:
        assert session.get(Tree, 2**63 - 1) is None
        assert session.get(Surface, big + 1).tree_id == big
        assert session.scalars(select(Surface).where(Surface.tree_id == 2**63 - 1)).all() == []


def test_an_sqlite_uri_filename_names_the_file_after_file_colon(tmp_path):
    database = tmp_path / "barkid.sqlite"
    assert sqlite_path(f"sqlite:///file:{database}?mode=ro&uri=true") == database
    assert sqlite_path(f"sqlite:///{database}") == database
    assert sqlite_path("sqlite://") is None
