"""Fixtures of the service tests: bark crops of `synth_small`, a prepared data directory (database
with a vocabulary and API keys), and a real `barkid serve` subprocess on a free 127.0.0.1 port."""

from __future__ import annotations

from pathlib import Path

import pytest

from indexer.pipeline.photos import crop_synth_dataset
from indexer.store.database import DATABASE_FILE, default_database_url
from tests.support.databases import DATABASE_ENGINES, copy_database, database_snapshot, query_rows  # noqa: F401
from tests.support.forest import Keys, Prepared, copy_prepared, prepare_data_dir  # noqa: F401
from tests.support.server import PROBLEM_BASE, REPO, Server, assert_problem, free_port  # noqa: F401  (shared by the app tests)

# Surfaces enrolled by the tests (one per tree); the frame-2 surfaces are never enrolled (novel).
ENROLLED = ("EL-tree-1_frame-1", "EL-tree-2_frame-1", "RP-tree-1_frame-1")
NEVER_ENROLLED = ("EL-tree-1_frame-2", "RP-tree-1_frame-2")
HELD_OUT_PER_SURFACE = 2
VOCABULARY_K = 128


@pytest.fixture(scope="session")
def synth_crops(synth_small: Path, tmp_path_factory) -> Path:
    """The photos of `synth_small` cropped to their bark window: <dir>/<surface_id>/<stem>.jpg (+ masks)."""
    return crop_synth_dataset(synth_small, tmp_path_factory.mktemp("crops") / "crops", progress=False)


def photos_of(crops: Path, surface_id: str) -> list[Path]:
    """The crops of one surface, sorted by name (masks excluded)."""
    return sorted(p for p in (crops / surface_id).glob("*.jpg"))


def split(crops: Path, surface_id: str) -> tuple[list[Path], list[Path]]:
    """(enrolled, held out): the last HELD_OUT_PER_SURFACE photos of the surface are held out."""
    photos = photos_of(crops, surface_id)
    return photos[:-HELD_OUT_PER_SURFACE], photos[-HELD_OUT_PER_SURFACE:]


def enroll_forest(server: Server, key: str, crops: Path, photos_per_surface: int) -> None:
    """Enroll each of ENROLLED over REST as its tree's one surface, from its first
    `photos_per_surface` photos that are not held out."""
    with server.client(key) as client:
        for label in ENROLLED:
            tree = client.post("/v1/trees", json={"external_ref": label.split("_")[0]})
            assert tree.status_code == 201, tree.text
            files = [("photos", (p.name, p.read_bytes(), "image/jpeg"))
                     for p in split(crops, label)[0][:photos_per_surface]]
            surface = client.post(f"/v1/trees/{tree.json()['id']}/surfaces", files=files, data={"label": label})
            assert surface.status_code == 201, surface.text


@pytest.fixture(scope="session")
def vocabulary_template(synth_crops: Path, tmp_path_factory) -> Prepared:
    """A data directory whose database holds a vocabulary (trained on the never-enrolled surfaces
    and the distractors, so enrolled photos are not in its training set) and three API keys.
    Tests copy it, so the costly vocabulary is trained once per test run."""
    data_dir = tmp_path_factory.mktemp("template") / "data"
    return prepare_data_dir(data_dir, [synth_crops / s for s in NEVER_ENROLLED], VOCABULARY_K)


def files_under(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()} if folder.exists() else set()


@pytest.fixture(scope="module")
def database_engine(request) -> str:
    """The module's database: "sqlite" (a file in the data dir, the default), or "postgres" in
    modules parametrized with ``pytest.mark.parametrize("database_engine", DATABASE_ENGINES,
    indirect=True, scope="module")`` (a database of the throwaway cluster, `-k postgres`)."""
    return getattr(request, "param", "sqlite")


@pytest.fixture(scope="session")
def postgres_template(postgres, vocabulary_template: Prepared) -> str:
    """A PostgreSQL database holding the rows of the SQLite template (vocabulary, the same API
    keys); modules get copies of it (CREATE DATABASE ... TEMPLATE). Returns its name."""
    name = "barkid_service_template"
    copy_database(default_database_url(vocabulary_template.data_dir), postgres.create_database(name))
    return name


@pytest.fixture(scope="module")
def prepared(vocabulary_template: Prepared, database_engine: str, tmp_path_factory) -> Prepared:
    """A fresh copy of the template data directory for one test module (without the SQLite file
    when the module runs on PostgreSQL: `service_database_url` is then its database)."""
    copy = copy_prepared(vocabulary_template, tmp_path_factory.mktemp("service") / "data")
    if database_engine == "postgres":
        for file in copy.data_dir.glob(DATABASE_FILE + "*"):
            file.unlink()
    return copy


@pytest.fixture(scope="module")
def service_database_url(prepared: Prepared, database_engine: str, request) -> str | None:
    """The database URL the module's server is given: None (the data dir's SQLite file), or a
    new PostgreSQL database copied from `postgres_template`, dropped after the module."""
    if database_engine == "sqlite":
        yield None
        return
    postgres = request.getfixturevalue("postgres")
    url = postgres.create_database(template=request.getfixturevalue("postgres_template"))
    yield url
    postgres.drop_database(url)


def database_env(url: str | None) -> dict[str, str]:
    """The environment that points a server at `url` (nothing for the data dir's SQLite file)."""
    return {"BARKID_DATABASE_URL": url} if url else {}


@pytest.fixture(scope="module")
def server(prepared: Prepared, service_database_url: str | None):
    """A started `barkid serve` on the module's data directory and database (modules that need
    other settings define their own)."""
    server = Server(prepared.data_dir, extra_env=database_env(service_database_url)).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def keys(prepared: Prepared):
    """The module's API keys, one per role."""
    return prepared.keys
