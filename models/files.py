"""The one durable-write helper of barkid: after a crash a file is either the old one or the
whole new one, never torn, and no temporary file is left.

It lives in `models`, the bottom layer, so that training and export (checkpoints, logs, ONNX
files) and the service (stored photos, the FAISS index and its sidecar, vocabularies, cached
signatures, staged uploads — through `indexer.core.files`) all write through it.
"""

from __future__ import annotations

import os
import re
import secrets
from pathlib import Path
from typing import BinaryIO

COPY_CHUNK = 1 << 20  # bytes per read when `data` is a file object
# The temporary file of a write in progress: ".<name>.<writer pid>-<8 hex>.tmp" beside the target.
TEMPORARY_NAME = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)-[0-9a-f]{8}\.tmp$")


def temporary_path(path: Path) -> Path:
    """Where `write_durable` stages the bytes of `path` (same folder, so the rename stays on one
    file system; the writer's pid in the name tells a crashed write from one in progress)."""
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stray_temporaries(folder: str | Path) -> list[Path]:
    """The temporary files of `write_durable` under `folder` (recursively) whose writing process
    is gone: what a crash in the middle of a write leaves. Writes of live processes are skipped."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    stray = []
    for path in folder.rglob(".*.tmp"):
        match = TEMPORARY_NAME.match(path.name)
        if match and path.is_file() and not _process_alive(int(match["pid"])):
            stray.append(path)
    return sorted(stray)


def write_durable(path: str | Path, data: bytes | BinaryIO) -> int:
    """Replace `path` with `data` (bytes, or a readable binary file copied in 1 MiB chunks)
    atomically and durably; returns the number of bytes written.

    The bytes go to a temporary file in the same folder (so that the rename stays on one file
    system; the folder is created), are flushed and fsynced, renamed over `path`, and the folder
    is fsynced so that the rename itself survives a crash. The temporary file is removed when
    anything fails (a full disk included: the OSError, errno ENOSPC / EDQUOT, is raised as is and
    `path` keeps its old content). The file gets the permissions of any new file (0o666 less the
    umask).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = temporary_path(path)
    handle = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    written = 0
    try:
        with os.fdopen(handle, "wb") as stream:
            if isinstance(data, (bytes, bytearray, memoryview)):
                written = stream.write(data)
            else:
                while chunk := data.read(COPY_CHUNK):
                    written += stream.write(chunk)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return written


def fsync_dir(folder: Path) -> None:
    """fsync of a folder, which makes a rename or a new file inside it durable (POSIX; a no-op
    where folders cannot be opened or synced)."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)
