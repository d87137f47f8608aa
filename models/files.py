"""Durable file writes for training and export outputs (checkpoints, logs, curves, ONNX files).

A crash or power cut mid-write must leave either the previous file or the new one, never a torn
one: `--resume` reads last.pt, and the service loads what `barkid export` wrote.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path


def write_durable(path: Path, data: bytes) -> None:
    """Replace `path` with `data` atomically and durably.

    The bytes go to a temporary file in the same folder (so that the rename stays on one file
    system), are flushed and fsynced, renamed over `path`, and the folder is fsynced so that the
    rename itself survives a crash. The temporary file is removed when anything fails. The file
    gets the permissions of any new file (0o666 less the umask).
    """
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
    handle = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def _fsync_folder(folder: Path) -> None:
    """fsync of a folder, which makes a rename inside it durable (POSIX; a no-op where folders
    cannot be opened, as on Windows)."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)
