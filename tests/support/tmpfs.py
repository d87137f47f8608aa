"""A small tmpfs to fill for real (ENOSPC without mocks): `mount -t tmpfs -o size=...` as root,
unmounted in a finally. Used by the disk-full tests and `benchmarks/faults.py`."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


class MountRefused(RuntimeError):
    """No tmpfs can be mounted here (not root, or mount is not permitted)."""


def mount(path: Path, size: str) -> Path:
    """Mount a tmpfs of `size` (e.g. "8m") at `path` (created); MountRefused when not allowed."""
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        raise MountRefused("mounting a tmpfs needs root")
    try:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                              capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as error:
        raise MountRefused(f"mount failed: {error}") from error
    if done.returncode != 0:
        raise MountRefused(f"mount -t tmpfs refused: {done.stderr.strip() or done.returncode}")
    return path


def unmount(path: Path) -> None:
    subprocess.run(["umount", str(path)], capture_output=True, timeout=30)
    if os.path.ismount(path):  # still busy (a process holds a file): detach it lazily
        subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=30)


@contextmanager
def tmpfs(path: Path, size: str) -> Iterator[Path]:
    """A mounted tmpfs for the block; MountRefused when it cannot be mounted."""
    mount(path, size)
    try:
        yield path
    finally:
        unmount(path)


@contextmanager
def mounted_tmpfs(path: Path, size: str) -> Iterator[Path]:
    """`tmpfs` for a test: skipped, with the reason, where no tmpfs can be mounted."""
    import pytest

    try:
        mount(path, size)
    except MountRefused as refused:
        pytest.skip(f"filling a disk for real needs a small tmpfs: {refused}")
    try:
        yield path
    finally:
        unmount(path)


def fill(folder: Path) -> Path:
    """A file that takes every free byte of `folder`'s file system (written in ever smaller
    pieces down to one byte); returns it, so that freeing the space is deleting it."""
    filler = folder / "filler.bin"
    with open(filler, "wb", buffering=0) as stream:
        for size in (1 << 16, 4096, 512, 1):
            try:
                while True:
                    stream.write(b"\0" * size)
            except OSError:
                pass
    return filler
