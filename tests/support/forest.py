"""A service data directory ready to serve: a database holding a vocabulary trained on some
photos, and one API key per role. Shared by the app tests' fixtures and `benchmarks/faults.py`."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from app.keys_cli import create_key
from app.settings import Settings
from indexer.pipeline.demo import demo_signature_conf
from indexer.pipeline.enroll import train_vocabulary_from
from indexer.pipeline.photos import discover_photos
from indexer.serving.backends import resolve_backend
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.database import Store


@dataclass
class Keys:
    identify: str
    enroll: str
    admin: str


@dataclass
class Prepared:
    data_dir: Path
    keys: Keys


def prepare_data_dir(data_dir: Path, vocabulary_photos: list[Path], k: int) -> Prepared:
    """Create `data_dir` with a k-word vocabulary of the photos under `vocabulary_photos` (folders
    of crops) for the served descriptor, and three API keys (identify, enroll, admin)."""
    settings = Settings(data_dir=data_dir)
    store = Store(settings.resolved_database_url, data_dir)
    backend = resolve_backend("auto")
    conf = demo_signature_conf(backend.name)
    items = [i for folder in vocabulary_photos for i in discover_photos(folder, progress=False)]
    vocabulary = train_vocabulary_from(items, backend, conf, k=k, progress=False)
    save_vocabulary(store, vocabulary, signature_conf=conf)
    store.dispose()
    keys = Keys(*(create_key(settings, role, f"test {role}") for role in ("identify", "enroll", "admin")))
    return Prepared(data_dir, keys)


def copy_prepared(template: Prepared, target: Path) -> Prepared:
    shutil.copytree(template.data_dir, target)
    return Prepared(target, template.keys)
