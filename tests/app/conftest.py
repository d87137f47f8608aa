"""Fixtures of the service tests: bark crops of `synth_small`, a prepared data directory (database
with a vocabulary and API keys), and a real `barkid serve` subprocess on a free 127.0.0.1 port."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from app.keys import create_key
from app.settings import Settings
from indexer.pipeline.demo import demo_signature_conf
from indexer.pipeline.enroll import train_vocabulary_from
from indexer.pipeline.photos import crop_synth_dataset, discover_photos
from indexer.serving.backends import resolve_backend
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.database import Store

REPO = Path(__file__).resolve().parents[2]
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


@dataclass
class Keys:
    identify: str
    enroll: str
    admin: str


@dataclass
class Prepared:
    data_dir: Path
    keys: Keys


@pytest.fixture(scope="session")
def vocabulary_template(synth_crops: Path, tmp_path_factory) -> Prepared:
    """A data directory whose database holds a vocabulary (trained on the never-enrolled surfaces
    and the distractors, so enrolled photos are not in its training set) and three API keys.
    Tests copy it, so the costly vocabulary is trained once per test run."""
    data_dir = tmp_path_factory.mktemp("template") / "data"
    settings = Settings(data_dir=data_dir)
    store = Store(settings.resolved_database_url, data_dir)
    backend = resolve_backend("auto")
    conf = demo_signature_conf(backend.name)
    items = [i for s in NEVER_ENROLLED for i in discover_photos(synth_crops / s, progress=False)]
    vocabulary = train_vocabulary_from(items, backend, conf, k=VOCABULARY_K, progress=False)
    save_vocabulary(store, vocabulary, signature_conf=conf)
    store.dispose()
    keys = Keys(*(create_key(settings, role, f"test {role}") for role in ("identify", "enroll", "admin")))
    return Prepared(data_dir, keys)


def copy_prepared(template: Prepared, target: Path) -> Prepared:
    shutil.copytree(template.data_dir, target)
    return Prepared(target, template.keys)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Server:
    """`barkid serve` in a subprocess (real uvicorn), with its log in <data_dir>/../server-N.log."""

    def __init__(self, data_dir: Path, extra_env: dict[str, str] | None = None,
                 extra_args: tuple[str, ...] = ()) -> None:
        self.data_dir = data_dir
        self.extra_args = extra_args
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, **(extra_env or {})}
        self.process: subprocess.Popen | None = None
        self.starts = 0

    @property
    def database(self) -> Path:
        return self.data_dir / "barkid.sqlite"

    def start(self, timeout: float = 60.0) -> Server:
        self.starts += 1
        self.log_path = self.data_dir.parent / f"server-{self.port}-{self.starts}.log"
        log = open(self.log_path, "wb")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
             "--data-dir", str(self.data_dir), "--log-level", "warning", *self.extra_args],
            cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"server exited with {self.process.returncode}:\n{self.log()}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        self.kill()
        raise RuntimeError(f"server did not start in {timeout} s:\n{self.log()}")

    def log(self, tail: int = 4000) -> str:
        return self.log_path.read_text(errors="replace")[-tail:]

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs (a crash)."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(10)

    def stop(self) -> None:
        """SIGTERM: graceful shutdown (the worker stops, the index is saved)."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.kill()

    def client(self, key: str | None = None, timeout: float = 60.0) -> httpx.Client:
        headers = {"X-API-Key": key} if key else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=timeout)


def database_snapshot(database: Path) -> dict[str, int]:
    """Row counts of every table, read-only (what "nothing written" is checked against)."""
    with sqlite3.connect(f"file:{database}?mode=ro", uri=True) as connection:
        tables = [r[0] for r in connection.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        return {t: connection.execute(f'SELECT count(*) FROM "{t}"').fetchone()[0] for t in tables}


def files_under(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()} if folder.exists() else set()


@pytest.fixture(scope="module")
def prepared(vocabulary_template: Prepared, tmp_path_factory) -> Prepared:
    """A fresh copy of the template data directory for one test module."""
    return copy_prepared(vocabulary_template, tmp_path_factory.mktemp("service") / "data")


@pytest.fixture(scope="module")
def server(prepared: Prepared):
    """A started `barkid serve` on the module's data directory (modules that need other settings
    define their own)."""
    server = Server(prepared.data_dir).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def keys(prepared: Prepared):
    """The module's API keys, one per role."""
    return prepared.keys
