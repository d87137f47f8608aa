"""The one codec of the database's array blobs: raw little-endian bytes next to their shape
(like COLMAP's ``database.db``), so that any language reads them back without pickle.

Every read and write of ``signatures.keypoints / descriptors / bow / neighbours`` goes through here.
"""

from __future__ import annotations

import numpy as np

from indexer.store.schema import SignatureRecord


def encode_keypoints(keypoints: np.ndarray) -> bytes:
    """(N, 4) float32 (x, y, size, angle) -> little-endian bytes."""
    kp = np.asarray(keypoints, dtype="<f4")
    if kp.ndim != 2 or kp.shape[1] != 4:
        raise ValueError(f"keypoints must be (N, 4), got {kp.shape}")
    return np.ascontiguousarray(kp).tobytes()


def decode_keypoints(blob: bytes, n: int) -> np.ndarray:
    """bytes -> (n, 4) float32."""
    return np.frombuffer(blob, dtype="<f4").reshape(n, 4)


def compact_descriptor_dtype(descriptors: np.ndarray) -> str:
    """uint8 when every value is an integer in 0..255 (SIFT), else float16 (learned, l2-normalised)."""
    d = np.asarray(descriptors)
    if d.dtype == np.uint8:
        return "uint8"
    if d.size == 0 or (d.min() >= 0 and d.max() <= 255 and np.all(d == np.round(d))):
        return "uint8"
    return "float16"


def encode_descriptors(descriptors: np.ndarray, dtype: str | None = None) -> tuple[int, int, str, bytes]:
    """(N, D) -> (rows, cols, dtype name, little-endian bytes); dtype defaults to the compact one."""
    d = np.asarray(descriptors)
    if d.ndim != 2:
        raise ValueError(f"descriptors must be (N, D), got {d.shape}")
    dtype = dtype or compact_descriptor_dtype(d)
    arr = np.ascontiguousarray(d.astype(np.dtype(dtype).newbyteorder("<")))
    return int(d.shape[0]), int(d.shape[1]), dtype, arr.tobytes()


def decode_descriptors(rows: int, cols: int, dtype: str, blob: bytes, *, as_stored: bool = False) -> np.ndarray:
    """-> (rows, cols) float32, or in the stored dtype (uint8 / float16, a read-only view of the
    blob) with `as_stored`, for callers that cast once inside their own buffer."""
    stored = np.frombuffer(blob, dtype=np.dtype(dtype).newbyteorder("<")).reshape(rows, cols)
    return stored if as_stored else stored.astype(np.float32)


def encode_bow(bow: np.ndarray) -> bytes:
    """(k,) -> float32 little-endian bytes."""
    return np.ascontiguousarray(np.asarray(bow, dtype="<f4").ravel()).tobytes()


def decode_bow(blob: bytes) -> np.ndarray:
    """bytes -> (k,) float32."""
    return np.frombuffer(blob, dtype="<f4").astype(np.float32)


def encode_neighbours(neighbours: np.ndarray) -> bytes:
    """(N, a) int -> int16 little-endian bytes (keypoint indices < 32768)."""
    nb = np.asarray(neighbours)
    if nb.size and int(nb.max()) > np.iinfo(np.int16).max:
        raise ValueError("too many keypoints for int16 neighbour indices")
    return np.ascontiguousarray(nb.astype("<i2")).tobytes()


def decode_neighbours(blob: bytes, n: int) -> np.ndarray:
    """bytes -> (n, a) int32."""
    flat = np.frombuffer(blob, dtype="<i2")
    a = flat.size // n if n else 0
    return flat.reshape(n, a).astype(np.int32)


def signature_keypoints(record: SignatureRecord) -> np.ndarray:
    """(n, 4) float32 keypoints of a stored signature."""
    return decode_keypoints(record.keypoints, record.n)


def signature_descriptors(record: SignatureRecord, *, as_stored: bool = False) -> np.ndarray:
    """(rows, cols) descriptors of a stored signature (float32, or the stored dtype)."""
    return decode_descriptors(record.descriptor_rows, record.descriptor_cols, record.descriptor_dtype,
                              record.descriptors, as_stored=as_stored)
