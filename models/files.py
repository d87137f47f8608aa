"""The one durable-write helper of barkid: after a crash a file is either the old one or the
whole new one, never torn, and no temporary file is left.

It lives in `models`, the bottom layer, so that training and export (checkpoints, logs, ONNX
files) and the service (stored photos, the FAISS index and its sidecar, vocabularies, cached
signatures, staged uploads — through `indexer.core.files`) all write through it.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import secrets
import socket
import time
from pathlib import Path
from typing import BinaryIO

COPY_CHUNK = 1 << 20  # bytes per read when `data` is a file object
# The temporary file of a write in progress, beside the target:
# ".<name>.<writer pid>-<writer's pid namespace: 8 hex>-<8 hex>.tmp".
TEMPORARY_NAME = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)-(?:(?P<namespace>[0-9a-f]{8})-)?[0-9a-f]{8}\.tmp$")


@functools.cache
def pid_namespace() -> str:
    """8 hex naming the pid namespace of this process on this host and boot: a pid means the
    same process only where this tag matches (containers on one data volume each have their own
    pids, and so have other hosts on a shared file system)."""
    parts = [socket.gethostname()]
    for source in ("/proc/sys/kernel/random/boot_id", "/proc/self/ns/pid"):
        try:
            parts.append(os.readlink(source) if source.endswith("/pid") else Path(source).read_text().strip())
        except OSError:
            parts.append("?")
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:8]


def temporary_path(path: Path) -> Path:
    """Where `write_durable` stages the bytes of `path` (same folder, so the rename stays on one
    file system; the writer's pid and pid namespace in the name tell a crashed write of this
    namespace from one in progress)."""
    return path.with_name(f".{path.name}.{os.getpid()}-{pid_namespace()}-{secrets.token_hex(4)}.tmp")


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


def _writer_gone(match: re.Match, path: Path, cutoff: float) -> bool:
    """Whether the write that left the temporary file `path` has ended: its pid is gone when the
    writer shared this pid namespace; otherwise (another container or host, or a name without a
    namespace) only once the file is older than `cutoff` (epoch seconds)."""
    if match["namespace"] == pid_namespace():
        return not _process_alive(int(match["pid"]))
    return path.stat().st_mtime < cutoff


def stray_temporaries(folder: str | Path, *, grace_s: float) -> list[Path]:
    """The temporary files of `write_durable` under `folder` (recursively) whose write has ended
    without its rename: what a crash in the middle of a write leaves. A writer of this pid
    namespace is judged by its pid, any other by the file's age (unmodified for `grace_s`): a pid
    alone says nothing across pid namespaces."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    cutoff = time.time() - grace_s
    stray = []
    for path in folder.rglob(".*.tmp"):
        match = TEMPORARY_NAME.match(path.name)
        try:
            if match and path.is_file() and _writer_gone(match, path, cutoff):
                stray.append(path)
        except FileNotFoundError:  # renamed or removed meanwhile
            continue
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
