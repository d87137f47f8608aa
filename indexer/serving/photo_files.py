"""Enrolled photos on disk: content-addressed files under ``<data dir>/images/<sha[:2]>/``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from indexer.core.files import write_durable

IMAGES_DIR = "images"
MAGIC_EXTENSIONS = (
    (b"\xff\xd8\xff", ".jpg"),
    (b"\x89PNG\r\n\x1a\n", ".png"),
    (b"BM", ".bmp"),
    (b"II*\x00", ".tif"),
    (b"MM\x00*", ".tif"),
    (b"RIFF", ".webp"),
)


def photo_extension(data: bytes) -> str:
    """The file extension of a photo's bytes, told by their magic number (".img" when unknown)."""
    return next((extension for magic, extension in MAGIC_EXTENSIONS if data.startswith(magic)), ".img")


def _write_once(path: Path, data: bytes) -> None:
    """Store a content-addressed file durably; skipped when it is already there."""
    if path.exists() and path.stat().st_size == len(data):
        return
    write_durable(path, data)


def store_photo(data_dir: Path, digest: str, data: bytes) -> Path:
    """Write the photo `data` (sha256 `digest`) under `data_dir`; returns its path relative to it."""
    relative = Path(IMAGES_DIR) / digest[:2] / (digest + photo_extension(data))
    _write_once(data_dir / relative, data)
    return relative


def store_mask(data_dir: Path, digest: str, mask: np.ndarray) -> Path | None:
    """Write a photo's bark mask (H, W) uint8 as PNG beside it; its relative path, or None when
    it cannot be encoded."""
    ok, png = cv2.imencode(".png", np.asarray(mask, np.uint8))
    if not ok:
        return None
    relative = Path(IMAGES_DIR) / digest[:2] / (digest + "_mask.png")
    _write_once(data_dir / relative, png.tobytes())
    return relative
