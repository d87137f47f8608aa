"""A saved FAISS index read back in one checked pass (`indexer.store.faiss_files`): real FAISS,
real files."""

from __future__ import annotations

import hashlib

import faiss
import numpy as np
import pytest

from indexer.core.files import write_durable
from indexer.store.faiss_files import CHUNK, ChecksumMismatch, read_checked_index, serialized_index


def saved_index(tmp_path, rows: int):
    index = faiss.IndexIDMap2(faiss.IndexFlatL2(8))
    vectors = np.random.default_rng(0).random((rows, 8), dtype=np.float32)
    index.add_with_ids(vectors, np.arange(rows, dtype=np.int64) + 100)
    path = tmp_path / "index.faiss"
    write_durable(path, serialized_index(index))
    return path, vectors


def test_an_index_larger_than_one_chunk_reads_back_whole_when_its_checksum_matches(tmp_path):
    path, vectors = saved_index(tmp_path, rows=3 * CHUNK // 32 + 7)  # the file spans several chunks
    assert path.stat().st_size > 3 * CHUNK
    index = read_checked_index(path, hashlib.sha256(path.read_bytes()).hexdigest())
    assert index.ntotal == len(vectors)
    distances, ids = index.search(vectors[:3], 1)
    assert ids.ravel().tolist() == [100, 101, 102] and np.allclose(distances, 0, atol=1e-4)


def test_a_file_whose_bytes_changed_is_refused_before_it_is_read_as_an_index(tmp_path):
    path, _ = saved_index(tmp_path, rows=50)
    recorded = hashlib.sha256(path.read_bytes()).hexdigest()
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ChecksumMismatch):
        read_checked_index(path, recorded)
    with pytest.raises(ChecksumMismatch):
        read_checked_index(path, None)  # no checksum recorded: nothing to trust
