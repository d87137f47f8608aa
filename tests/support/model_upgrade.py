"""What a model upgrade test needs in its data dir: the new model's vocabulary stored beside the
served one (what `barkid index vocab --descriptor NAME` leaves), calibration folders, and a small
enrolled forest. Shared by the single-process and the two-process upgrade tests."""

from __future__ import annotations

import shutil
from pathlib import Path

from indexer.pipeline.demo import demo_signature_conf
from indexer.pipeline.enroll import train_vocabulary_from
from indexer.pipeline.photos import discover_photos
from indexer.serving.backends import resolve_backend
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.database import Store
from tests.support.server import Server


def store_vocabulary(database_url: str | None, data_dir: Path, model: str, folders: list[Path], k: int) -> None:
    """Train `model`'s vocabulary on the photos under `folders` and store it (the served one stays)."""
    store = Store(database_url, data_dir)
    try:
        backend = resolve_backend(model)
        conf = demo_signature_conf(backend.name)
        items = [i for folder in folders for i in discover_photos(folder, progress=False)]
        save_vocabulary(store, train_vocabulary_from(items, backend, conf, k=k, progress=False), signature_conf=conf)
    finally:
        store.dispose()


def calibration_folders(data_dir: Path, positives: list[Path], negatives: list[Path]) -> dict[str, list[str]]:
    """Copy the photos into `calibration/positives` and `calibration/negatives` of the data dir;
    the request body's folders."""
    root = data_dir / "calibration"
    for name, photos in (("positives", positives), ("negatives", negatives)):
        (root / name).mkdir(parents=True)
        for photo in photos:
            shutil.copy(photo, root / name / photo.name)
    return {"positives": ["calibration/positives"], "negatives": ["calibration/negatives"]}


def enroll_forest(server: Server, key: str, surfaces: dict[str, list[Path]]) -> None:
    """One tree per surface label (`<tree>_<frame>`), the surface enrolled with its photos."""
    with server.client(key) as client:
        for label, photos in surfaces.items():
            tree = client.post("/v1/trees", json={"external_ref": label.split("_")[0]})
            assert tree.status_code == 201, tree.text
            files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
            surface = client.post(f"/v1/trees/{tree.json()['id']}/surfaces", files=files, data={"label": label})
            assert surface.status_code == 201, surface.text
