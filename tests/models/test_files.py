"""`models.files.write_durable`: the whole new content or the old one, and no temporary file left."""

import io
from pathlib import Path

import pytest

from models import files
from models.files import write_durable


def test_write_durable_creates_and_replaces_a_file_and_leaves_only_it(tmp_path):
    path = tmp_path / "log.json"
    write_durable(path, b"first")
    write_durable(path, b"second")
    assert path.read_bytes() == b"second"
    assert [p.name for p in tmp_path.iterdir()] == ["log.json"]


def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    write_durable(path, b"old")

    def refuse(source: Path, target: Path) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(files.os, "replace", refuse)
    with pytest.raises(OSError, match="disk full"):
        write_durable(path, b"new")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_write_durable_copies_a_stream_into_a_new_folder_and_counts_its_bytes(tmp_path):
    source = io.BytesIO(b"x" * (3 * files.COPY_CHUNK + 5))
    path = tmp_path / "uploads" / "job-1" / "photo.jpg"
    assert write_durable(path, source) == 3 * files.COPY_CHUNK + 5
    assert path.read_bytes() == b"x" * (3 * files.COPY_CHUNK + 5)
    assert [p.name for p in path.parent.iterdir()] == ["photo.jpg"]
