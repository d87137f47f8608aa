"""The array codec: every blob round-trips exactly (or within float16 for learned descriptors),
and a stored signature row decodes to its arrays without pickle."""

from __future__ import annotations

import numpy as np
import pytest

from indexer.store.blobs import (
    decode_bow,
    decode_descriptors,
    decode_keypoints,
    decode_neighbours,
    encode_bow,
    encode_descriptors,
    encode_keypoints,
    encode_neighbours,
    signature_descriptors,
    signature_keypoints,
)
from indexer.store.schema import SignatureRecord


def test_array_blobs_round_trip():
    rng = np.random.default_rng(0)
    keypoints = rng.uniform(0, 1000, (37, 4)).astype(np.float32)
    assert np.array_equal(decode_keypoints(encode_keypoints(keypoints), 37), keypoints)
    sift = rng.integers(0, 256, (37, 128)).astype(np.float32)  # SIFT: integers 0..255 -> uint8
    rows, cols, dtype, blob = encode_descriptors(sift)
    assert (rows, cols, dtype, len(blob)) == (37, 128, "uint8", 37 * 128)
    assert np.array_equal(decode_descriptors(rows, cols, dtype, blob), sift)
    learned = rng.normal(size=(37, 128)).astype(np.float32)
    learned /= np.linalg.norm(learned, axis=1, keepdims=True)
    rows, cols, dtype, blob = encode_descriptors(learned)
    assert dtype == "float16" and len(blob) == 37 * 128 * 2
    assert np.abs(decode_descriptors(rows, cols, dtype, blob) - learned).max() < 1e-3
    bow = rng.random(1000).astype(np.float32)
    assert np.array_equal(decode_bow(encode_bow(bow)), bow)
    neighbours = rng.integers(0, 37, (37, 15))
    assert np.array_equal(decode_neighbours(encode_neighbours(neighbours), 37), neighbours)
    with pytest.raises(ValueError, match="keypoints must be"):
        encode_keypoints(np.zeros((3, 2)))


def test_a_signature_row_decodes_to_float32_or_to_its_stored_dtype():
    rng = np.random.default_rng(1)
    keypoints = rng.random((9, 4)).astype(np.float32)
    descriptors = rng.integers(0, 256, (9, 128)).astype(np.float32)
    rows, cols, dtype, blob = encode_descriptors(descriptors)
    record = SignatureRecord(n=9, keypoints=encode_keypoints(keypoints), descriptor_rows=rows,
                             descriptor_cols=cols, descriptor_dtype=dtype, descriptors=blob)
    assert np.array_equal(signature_keypoints(record), keypoints)
    as_float = signature_descriptors(record)
    assert as_float.dtype == np.float32 and np.array_equal(as_float, descriptors)
    stored = signature_descriptors(record, as_stored=True)
    assert stored.dtype == np.uint8 and np.array_equal(stored, descriptors)
