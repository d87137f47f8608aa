"""The database of one service: engine (SQLite pragmas), Alembic migrations, the default URL,
and `Store` — a session factory with the settings-table helpers. The tables are in `schema`.

SQLite is the default (``<data dir>/barkid.sqlite``) with foreign keys ON, WAL journal and
``synchronous=FULL`` on every connection, so an acknowledged write survives a crash; nothing here
is SQLite-only, so a PostgreSQL URL works by configuration. The schema is created by Alembic
(`upgrade_database`), never by ``create_all`` in the service.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.orm import Session, sessionmaker

from indexer.store.schema import Setting

DEFAULT_DATA_DIR = Path("data")
DATABASE_FILE = "barkid.sqlite"

# Keys of the settings table used by the indexer.
SETTING_THRESHOLD = "threshold"
SETTING_THRESHOLD_INFO = "threshold_calibration"  # JSON: rates, counts, target, time
SETTING_INDEX_GENERATION = "index_generation"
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
    return Path(parsed.database)


def make_engine(url: str, **kwargs: Any) -> Engine:
    """An engine for `url`; for SQLite the file's folder is created and the pragmas are set."""
    path = sqlite_path(url)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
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
    """Run ``alembic upgrade head`` on `url` programmatically (the service does this on start)."""
    path = sqlite_path(url)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
    command.upgrade(alembic_config(url), revision)


def default_index_path(url: str, data_dir: Path | None = None) -> Path:
    """Where the FAISS BoW index lives: beside a SQLite file, else in the data dir."""
    path = sqlite_path(url)
    if path is not None:
        return path.with_name(path.stem + ".bow.faiss")
    return Path(data_dir or DEFAULT_DATA_DIR) / "barkid.bow.faiss"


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
        """Store `value` (str as is, anything else as JSON) under `key`."""
        text = value if isinstance(value, str) else json.dumps(value)
        if session is None:
            with self.session() as own:
                self.set_setting(key, text, own)
            return
        row = session.get(Setting, key)
        if row is None:
            session.add(Setting(key=key, value=text))
        else:
            row.value = text
        session.flush()

    def get_json_setting(self, key: str, default: Any = None, session: Session | None = None) -> Any:
        text = self.get_setting(key, None, session)
        return default if text is None else json.loads(text)

    def index_generation(self, session: Session | None = None) -> int:
        return int(self.get_setting(SETTING_INDEX_GENERATION, "0", session) or 0)

    def bump_index_generation(self, session: Session) -> int:
        """Increment the index generation inside `session`'s transaction; returns the new value."""
        generation = self.index_generation(session) + 1
        self.set_setting(SETTING_INDEX_GENERATION, str(generation), session)
        return generation

    def dispose(self) -> None:
        self.engine.dispose()
