"""A FAISS index to and from its file without spare copies of its bytes: saved from one
serialised snapshot (no second copy of it as `bytes`), read back in one pass — its bytes
checksummed as they stream from the open file, then the index read from the same file — so that
loading never holds the file's bytes beside the index it becomes (at 10⁵ photos the vote index is
1.6 GB: reading the bytes first and deserialising them peaked at 5 GB)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import faiss

CHUNK = 1 << 20


class ChecksumMismatch(ValueError):
    """The file's bytes do not hash to the checksum its sidecar recorded."""


def serialized_index(index: faiss.Index) -> memoryview:
    """The index's bytes as one snapshot (FAISS's serialisation, not copied again): what
    `write_durable` writes and the sidecar's checksum hashes, while the index itself moves on."""
    return memoryview(faiss.serialize_index(index))


def read_checked_index(path: Path | str, sha256: str | None) -> faiss.Index:
    """The FAISS index saved at `path` whose bytes hash (SHA-256, hex) to `sha256`; the file is
    opened once, so a concurrent replacement (a rename over it) cannot swap what was checked for
    what is read. ChecksumMismatch when it does not match; FAISS's RuntimeError when it is not an
    index."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for chunk in iter(lambda: file.read(CHUNK), b""):
            digest.update(chunk)
        if digest.hexdigest() != sha256:
            raise ChecksumMismatch(f"{path}: its bytes do not match the recorded checksum")
        file.seek(0)
        return faiss.read_index(faiss.PyCallbackIOReader(file.read, CHUNK))
