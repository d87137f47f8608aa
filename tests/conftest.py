"""Shared fixtures. `synth_small` is used by many test modules: keep its name and content stable.
`postgres` and `database_url` give tests a throwaway PostgreSQL database beside SQLite."""

from pathlib import Path

import pytest

from indexer.synth import SynthConf, main
from tests.support.databases import DATABASE_ENGINES
from tests.support.postgres import PostgresServer, PostgresUnavailable, start_postgres


@pytest.fixture(scope="session")
def synth_small(tmp_path_factory) -> Path:
    """A synthetic dataset made once per session: 3 trees = 6 surfaces = 72 framed photos at
    1600x1200, plus 6 distractors (seed 7). Returns the dataset directory (manifest.json inside)."""
    out = tmp_path_factory.mktemp("synth_small") / "dataset"
    return main(SynthConf(trees=3, seed=7, distractors=6, size=(1600, 1200), workers=2, progress=False), out)


# ------------------------------------------------------------------------------ databases

@pytest.fixture(scope="session")
def postgres() -> PostgresServer:
    """One throwaway PostgreSQL cluster for the test run (tests/support/postgres.py); the tests
    that need it are skipped, with the reason, where no server can be started."""
    try:
        server = start_postgres()
    except PostgresUnavailable as error:
        pytest.skip(f"PostgreSQL unavailable: {error}")
    yield server
    server.stop()


@pytest.fixture(params=DATABASE_ENGINES)
def database_url(request, tmp_path) -> str:
    """A fresh, empty database for one test, on each database engine: a SQLite file under tmp_path, or a
    new database of the `postgres` cluster (dropped afterwards)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'db' / 'barkid.sqlite'}"
        return
    server: PostgresServer = request.getfixturevalue("postgres")
    url = server.create_database()
    yield url
    server.drop_database(url)
