"""The one durable-write helper: a file is either absent or complete after a crash.

Everything the service acknowledges or derives on disk (stored photos, the FAISS index and its
sidecar, vocabularies, cached signatures, staged uploads) is written by `write_durable`: a
temporary file in the same folder, flushed and fsynced, renamed over the target, then the folder
fsynced so that the rename itself survives a power cut.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import BinaryIO

COPY_CHUNK = 1 << 20


def fsync_dir(path: Path) -> None:
    """fsync a directory so a rename inside it survives a power cut (no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_durable(path: str | Path, data: bytes | BinaryIO) -> int:
    """Write `data` (bytes, or a readable binary file copied in 1 MiB chunks) to `path`
    atomically and durably; returns the number of bytes written. The folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    written = 0
    try:
        with os.fdopen(fd, "wb") as handle:
            if isinstance(data, (bytes, bytearray, memoryview)):
                written = handle.write(data)
            else:
                while chunk := data.read(COPY_CHUNK):
                    written += handle.write(chunk)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return written


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of `data` (photos are content-addressed by it)."""
    return hashlib.sha256(data).hexdigest()
