"""The database of one service: engine (SQLite pragmas), Alembic migrations, the default URL,
and `Store` — a session factory with the settings-table helpers. The tables are in `schema`.

SQLite is the default (``<data dir>/barkid.sqlite``) with foreign keys ON, WAL journal and
``synchronous=FULL`` on every connection, so an acknowledged write survives a crash. PostgreSQL
(``postgresql+psycopg://...``, the ``postgres`` extra) is tested alike; the writes several
processes may race on (settings, ``index_generation``) are single upserts and locked reads, so
they hold under its READ COMMITTED. The schema is created by Alembic
(`upgrade_database`), never by ``create_all`` in the service.
"""

from __future__ import annotations

import fcntl
import json
import os
import stat
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from alembic import command
from alembic.config import Config
from sqlalchemy import Integer, Text, cast, create_engine, event, select, update
from sqlalchemy.dialects.postgresql import insert as postgresql_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.orm.util import identity_key

from indexer.store.index_changes import GENERATION_KEY, record_changes
from indexer.store.schema import Base, Setting, utcnow

DEFAULT_DATA_DIR = Path("data")
DATABASE_FILE = "barkid.sqlite"

# Keys of the settings table used by the indexer.
SETTING_THRESHOLD = "threshold"
SETTING_THRESHOLD_INFO = "threshold_calibration"  # JSON: rates, counts, target, time
SETTING_INDEX_GENERATION = GENERATION_KEY
SETTING_VOCABULARY = "vocabulary_version"  # active vocabulary version (of the active model)
SETTING_DESCRIPTOR_MODEL = "descriptor_model"  # model_id the signatures were computed with


def default_database_url(data_dir: Path | str | None = None) -> str:
    """The one default database: the SQLite file ``<data_dir>/barkid.sqlite`` (absolute, so that
    a later ``cd`` does not move it)."""
    return f"sqlite:///{(Path(data_dir or DEFAULT_DATA_DIR) / DATABASE_FILE).resolve()}"




def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    """Every SQLite connection: foreign keys enforced, WAL journal, fsync on every commit."""
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=FULL")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.close()


def sqlite_path(url: str) -> Path | None:
    """The file of a SQLite URL, or None for other databases / in-memory SQLite."""
    parsed = make_url(url)
    if not parsed.drivername.startswith("sqlite") or not parsed.database or parsed.database == ":memory:":
        return None
    database = parsed.database
    if str(parsed.query.get("uri", "")).lower() in ("true", "1") and database.startswith("file:"):
        # An SQLite URI filename (`sqlite:///file:/path?mode=ro&uri=true`): the path after `file:`.
        database = urlsplit(database).path
    return Path(database)


PRIVATE_FILE = 0o600  # the database, its -wal / -shm and the index files: the owner alone
PRIVATE_DIR = 0o700  # the data directory
SQLITE_COMPANIONS = ("", "-wal", "-shm", "-journal")
MIGRATE_LOCK_SUFFIX = ".migrate-lock"  # beside a SQLite file: serialises migrating processes


def restrict_permissions(paths: list[Path], mode: int) -> list[Path]:
    """chmod each existing path of `paths` whose permission bits are wider than `mode` (they
    may only lose bits); returns the paths changed."""
    changed = []
    for path in paths:
        try:
            current = stat.S_IMODE(path.stat().st_mode)
        except FileNotFoundError:
            continue
        if current & ~mode:
            os.chmod(path, current & mode)
            changed.append(path)
    return changed


def sqlite_files(url: str) -> list[Path]:
    """The files of a SQLite database (the file, -wal, -shm, -journal); [] for other databases.
    SQLite gives its -wal / -shm the database file's permissions."""
    path = sqlite_path(url)
    return [] if path is None else [path.with_name(path.name + suffix) for suffix in SQLITE_COMPANIONS]


def make_engine(url: str, **kwargs: Any) -> Engine:
    """An engine for `url`; for SQLite the file's folder is created and the pragmas are set."""
    path = sqlite_path(url)
    if path is not None:
        path.parent.mkdir(mode=PRIVATE_DIR, parents=True, exist_ok=True)
        kwargs.setdefault("connect_args", {"check_same_thread": False, "timeout": 30})
    engine = create_engine(url, **kwargs)
    if engine.dialect.name == "sqlite":
        event.listen(engine, "connect", _sqlite_pragmas)
    return engine


MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"


def alembic_config(url: str) -> Config:
    """The Alembic config of barkid's migrations (no alembic.ini needed) for database `url`."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def upgrade_database(url: str, revision: str = "head") -> None:
    """Run ``alembic upgrade head`` on `url` programmatically (the service does this on start).

    Processes starting together migrate one after the other: PostgreSQL through an advisory
    lock (migrations/env.py), SQLite — whose DDL runs outside a transaction — through an
    exclusive ``flock`` on ``<database>.migrate-lock`` beside the file."""
    path = sqlite_path(url)
    if path is None:
        command.upgrade(alembic_config(url), revision)
        return
    path.parent.mkdir(mode=PRIVATE_DIR, parents=True, exist_ok=True)
    path.touch(mode=PRIVATE_FILE, exist_ok=True)  # created private, before SQLite opens it
    lock = os.open(path.with_name(path.name + MIGRATE_LOCK_SUFFIX), os.O_RDWR | os.O_CREAT, PRIVATE_FILE)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        command.upgrade(alembic_config(url), revision)
    finally:
        os.close(lock)  # closing releases the lock


def default_index_path(url: str, data_dir: Path | None = None) -> Path:
    """Where the FAISS BoW index lives: beside a SQLite file, else in the data dir."""
    path = sqlite_path(url)
    if path is not None:
        return path.with_name(path.stem + ".bow.faiss")
    return Path(data_dir or DEFAULT_DATA_DIR) / "barkid.bow.faiss"


def votes_beside(index: Path) -> Path:
    """The vote index's file beside the BoW index file `index`: ``<name>.votes.faiss``."""
    return index.with_name(index.name.removesuffix(".bow.faiss").removesuffix(".faiss") + ".votes.faiss")


def model_index_path(index: Path, descriptor_model: str) -> Path:
    """A BoW index file of its own for `descriptor_model` beside `index` (a model upgrade's, built
    while `index` serves the old model): ``<name>.<model, filename-safe>.bow.faiss``."""
    safe = "".join(c if c.isalnum() or c in "-_" else "-" for c in descriptor_model)
    return index.with_name(index.name.removesuffix(".bow.faiss").removesuffix(".faiss") + f".{safe}.bow.faiss")


class Store:
    """The database of one service: an engine, a session factory and the settings helpers.

    `upgrade` runs the migrations first (the default); pass False when the caller already did.
    """

    def __init__(self, url: str | None = None, data_dir: Path | str | None = None,
                 *, upgrade: bool = True) -> None:
        self.data_dir = Path(data_dir) if data_dir is not None else DEFAULT_DATA_DIR
        self.url = url = url or default_database_url(self.data_dir)
        if upgrade:
            upgrade_database(url)
        self.engine = make_engine(url)
        self.sessionmaker = sessionmaker(self.engine, expire_on_commit=False)

    @property
    def index_path(self) -> Path:
        return default_index_path(self.url, self.data_dir)

    @property
    def votes_path(self) -> Path:
        """Where the vote index lives: beside the BoW index, ``<name>.votes.faiss``."""
        return votes_beside(self.index_path)

    def restrict_permissions(self) -> list[Path]:
        """Make the data dir and every folder under it 0700, and every file under it, the SQLite
        files and the index files 0600 where they are wider (a data dir from an older version, or
        written by a process with a wider umask); returns the paths changed. Links are left alone."""
        index, votes = self.index_path, self.votes_path
        files = [*sqlite_files(self.url), index, index.with_name(index.name + ".json"), votes,
                 *(votes.with_name(votes.name + suffix) for suffix in (".json", ".photos.npz"))]
        folders = [self.data_dir]
        for root, subfolders, names in os.walk(self.data_dir):
            folders += [Path(root, name) for name in subfolders if not Path(root, name).is_symlink()]
            files += [Path(root, name) for name in names if not Path(root, name).is_symlink()]
        return restrict_permissions(folders, PRIVATE_DIR) + restrict_permissions(list(dict.fromkeys(files)),
                                                                                 PRIVATE_FILE)

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session in one transaction: committed on success, rolled back on any exception."""
        with self.sessionmaker() as session, session.begin():
            yield session

    def get_setting(self, key: str, default: str | None = None, session: Session | None = None) -> str | None:
        if session is not None:
            row = session.get(Setting, key)
            return row.value if row is not None else default
        with self.sessionmaker() as own:
            row = own.get(Setting, key)
            return row.value if row is not None else default

    def set_setting(self, key: str, value: Any, session: Session | None = None) -> None:
        """Store `value` (str as is, anything else as JSON) under `key`: one upsert, so two
        processes setting a new key at once do not collide on the primary key."""
        text = value if isinstance(value, str) else json.dumps(value)
        if session is None:
            with self.session() as own:
                self.set_setting(key, text, own)
            return
        _upsert_setting(session, key, text, text)

    def get_json_setting(self, key: str, default: Any = None, session: Session | None = None) -> Any:
        text = self.get_setting(key, None, session)
        return default if text is None else json.loads(text)

    def index_generation(self, session: Session | None = None) -> int:
        """The generation of the enrolled set. With `session` — a writer's transaction (enrollment,
        deletion) — the row is read ``FOR UPDATE`` and stays locked until that transaction ends:
        writers of other processes queue on it, so the number read is the last one committed and
        `bump_index_generation` in the same transaction makes it exactly one more (PostgreSQL's
        READ COMMITTED; SQLite has one writer at a time anyway). Without a session: a plain read."""
        if session is None:
            return int(self.get_setting(SETTING_INDEX_GENERATION, "0") or 0)
        # The insert creates the row on the first write ever (a concurrent creator wins quietly);
        # on SQLite, being a write, it also takes the database's write lock before the read.
        _insert_setting_if_absent(session, SETTING_INDEX_GENERATION, "0")
        locked = select(Setting.value).where(Setting.key == SETTING_INDEX_GENERATION).with_for_update()
        return int(session.scalars(locked).one())

    def bump_index_generation(self, session: Session, *, added: Iterable[int] = (),
                              removed: Iterable[int] = ()) -> int:
        """Increment the index generation inside `session`'s transaction, atomically in the
        database (``value = value + 1``: concurrent writers each get their own number, none is
        lost), and log the image ids it `added` and `removed` (neither: an ``all`` change, which
        processes catching up rebuild for; `index_changes`). Returns the new value."""
        incremented = cast(cast(Setting.value, Integer) + 1, Text)
        generation = int(_upsert_setting(session, SETTING_INDEX_GENERATION, "1", incremented))
        record_changes(session, generation, added, removed)
        return generation

    def dispose(self) -> None:
        self.engine.dispose()


def _dialect_insert(session: Session):
    """The insert construct with ON CONFLICT of the session's dialect, or None."""
    name = session.get_bind().dialect.name
    if name == "postgresql":
        return postgresql_insert
    if name == "sqlite":
        return sqlite_insert
    return None


def _forget_setting(session: Session, key: str) -> None:
    """Drop the session's cached row of `key` after a Core statement changed it."""
    cached = session.identity_map.get(identity_key(Setting, key))
    if cached is not None:
        session.expire(cached)


def _upsert_setting(session: Session, key: str, inserted: str, updated: Any) -> str:
    """INSERT `inserted` under `key`, or, when the key exists, SET value = `updated` (a string or
    a SQL expression of the current value); returns the value stored. One statement, so the row
    lock of PostgreSQL serialises concurrent writers and the primary key never collides."""
    insert = _dialect_insert(session)
    now = utcnow()
    if insert is None:  # other databases: lock, then update or add
        row = session.scalars(select(Setting).where(Setting.key == key).with_for_update()).first()
        if row is None:
            session.add(Setting(key=key, value=inserted, updated=now))
        else:
            session.execute(update(Setting).where(Setting.key == key).values(value=updated, updated=now))
        session.flush()
        _forget_setting(session, key)
        return session.scalars(select(Setting.value).where(Setting.key == key)).one()
    statement = insert(Setting).values(key=key, value=inserted, updated=now).on_conflict_do_update(
        index_elements=[Setting.key], set_={"value": updated, "updated": now}).returning(Setting.value)
    value = session.execute(statement).scalar_one()
    _forget_setting(session, key)
    return value


def insert_if_absent(session: Session, table: type[Base], unique: list[Any], **values: Any) -> None:
    """INSERT a row of `table` unless one with the same `unique` columns exists: one
    ON CONFLICT DO NOTHING statement, so processes inserting the same row at once (two servers
    starting on one database) do not fail on the unique constraint."""
    insert = _dialect_insert(session)
    if insert is None:  # other databases: add and flush (a concurrent duplicate fails loudly)
        session.add(table(**values))
        session.flush()
        return
    session.execute(insert(table).values(**values).on_conflict_do_nothing(index_elements=unique))


def _insert_setting_if_absent(session: Session, key: str, value: str) -> None:
    insert_if_absent(session, Setting, [Setting.key], key=key, value=value, updated=utcnow())

