"""A gallery of blurred-noise photos on a real store: identifiers of a named descriptor with a tiny
random vocabulary, the photos, and the signature rows per model (the model upgrade tests)."""

from __future__ import annotations

import cv2
import numpy as np

from indexer.core.signatures import SIGNATURE_PRESETS, make_backend
from indexer.core.vocabulary import train_vocabulary
from indexer.serving.identifier import Identifier
from indexer.store.bow_index import BowIndex
from indexer.store.database import Store
from indexer.store.schema import SignatureRecord


def identifier_of(store: Store, name: str, index_path=None) -> Identifier:
    """An identifier of descriptor `name` with a tiny random vocabulary (BoW index of its own file)."""
    backend = make_backend(name)
    rng = np.random.default_rng(0)
    vocabulary = train_vocabulary([rng.random((400, 128)).astype(np.float32)], k=8, descriptor_model=backend.model_id)
    return Identifier(store, backend, SIGNATURE_PRESETS[name], vocabulary,
                      BowIndex(8, index_path or store.index_path), prefilter="bow")


def bark(seed: int) -> bytes:
    """A 400 × 300 PNG of blurred noise: SIFT finds blobs in it, and no two seeds match."""
    rng = np.random.default_rng(seed)
    return cv2.imencode(".png", cv2.GaussianBlur(rng.integers(0, 256, (300, 400), dtype=np.uint8), (0, 0), 2))[1].tobytes()


def rows_by_model(store: Store) -> dict[str, int]:
    """Signature rows per descriptor model."""
    with store.sessionmaker() as session:
        models = [r.descriptor_model for r in session.query(SignatureRecord)]
    return {m: models.count(m) for m in set(models)}
