"""The descriptor backend a service runs (`resolve_backend`) and its row in the models table."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import select

from indexer.core.signatures import DescriptorBackend, OnnxBackend, make_backend
from indexer.store.database import Store
from indexer.store.schema import ModelRecord

# What `auto` serves: DeepBark int8, the descriptor the held-out evaluation ranks first
# (source: docs/decisions/auto-descriptor.md). Name ``sift`` (BARKID_DESCRIPTOR) to serve SIFT.
AUTO_DESCRIPTOR = "deepbark"


def resolve_backend(descriptor: str = "auto", precision: str = "int8",
                    weights_dir: Path | None = None) -> DescriptorBackend:
    """A descriptor backend by name; ``auto`` is `AUTO_DESCRIPTOR`.

    Raises `signatures.BackendUnavailable` when a learned model's weights are missing."""
    return make_backend(AUTO_DESCRIPTOR if descriptor == "auto" else descriptor, precision, weights_dir)


def register_model(store: Store, backend: DescriptorBackend) -> None:
    """Record the backend's descriptor model in the models table (once per name/precision/hash).

    Learned models (`OnnxBackend`): the ONNX file's sha256, precision and path; hand-crafted ones:
    precision "none" and the model id's version part in place of a hash."""
    descriptor = backend._descriptor if isinstance(backend, OnnxBackend) else None
    sha = getattr(descriptor, "sha256", None) or str(backend.model_id).split(":", 1)[-1]
    precision = getattr(descriptor, "precision", None) or "none"
    path = getattr(descriptor, "path", None)
    with store.session() as session:
        exists = session.scalars(select(ModelRecord.id).where(
            ModelRecord.name == backend.name, ModelRecord.precision == str(precision),
            ModelRecord.sha256 == str(sha)[:64])).first()
        if exists is None:
            session.add(ModelRecord(name=backend.name, precision=str(precision), sha256=str(sha)[:64],
                                    path=str(path) if path is not None else None))
