"""Enrolled photos on disk: content-addressed files under ``<data dir>/images/<sha[:2]>/``.

One file may back the image rows of several surfaces (same bytes), so a file is removed only
after the commit that deleted its last row, and only when no row references it any more
(`remove_unreferenced`). A crash between that commit and the unlink leaves an orphan file;
`sweep_orphans` removes those (and stray temporary files of interrupted writes) on start and in
the periodic housekeeping. A file written and not yet committed looks the same, so only orphans
older than a grace age go: the writes of other processes on the same data dir are never in it.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np
from sqlalchemy import or_, select

from indexer.core.files import stray_temporaries, write_durable
from indexer.store.database import Store
from indexer.store.schema import ImageRecord

log = logging.getLogger("barkid.photos")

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
    if data[4:8] == b"ftyp":  # ISO-BMFF: the only such photos decode_image accepts are HEIC/HEIF
        return ".heic"
    return next((extension for magic, extension in MAGIC_EXTENSIONS if data.startswith(magic)), ".img")


def _write_once(path: Path, data: bytes) -> bool:
    """Store a content-addressed file durably; when it is already there, only its modification
    time is renewed, so that a sweep sees a file a write is about to commit as young. Whether
    the file is new (this write made it: only then is it the write's to remove again)."""
    existed = path.exists()
    if existed and path.stat().st_size == len(data):
        try:
            os.utime(path)
            return False
        except FileNotFoundError:  # swept meanwhile: write it again
            existed = False
    write_durable(path, data)
    return not existed


def store_photo(data_dir: Path, digest: str, data: bytes, created: list[Path] | None = None) -> Path:
    """Write the photo `data` (sha256 `digest`) under `data_dir`; returns its path relative to it,
    also appended to `created` when this write made the file."""
    relative = Path(IMAGES_DIR) / digest[:2] / (digest + photo_extension(data))
    if _write_once(data_dir / relative, data) and created is not None:
        created.append(relative)
    return relative


def store_mask(data_dir: Path, digest: str, mask: np.ndarray, created: list[Path] | None = None) -> Path | None:
    """Write a photo's bark mask (H, W) uint8 as PNG beside it; its relative path (appended to
    `created` when this write made the file), or None when it cannot be encoded."""
    ok, png = cv2.imencode(".png", np.asarray(mask, np.uint8))
    if not ok:
        return None
    relative = Path(IMAGES_DIR) / digest[:2] / (digest + "_mask.png")
    if _write_once(data_dir / relative, png.tobytes()) and created is not None:
        created.append(relative)
    return relative


def referenced_paths(store: Store, paths: Iterable[str] | None = None) -> set[str]:
    """The photo / mask paths (relative to the data dir) that image rows reference; only among
    `paths` when given (None: all of them)."""
    query = select(ImageRecord.path, ImageRecord.mask_path)
    if paths is not None:
        paths = sorted(set(paths))
        if not paths:
            return set()
        query = query.where(or_(ImageRecord.path.in_(paths), ImageRecord.mask_path.in_(paths)))
    with store.sessionmaker() as session:
        rows = session.execute(query).all()
    return {p for row in rows for p in row if p is not None}


def remove_unreferenced(store: Store, paths: Iterable[str | None]) -> int:
    """Unlink those of `paths` (relative to the data dir) that no image row references; call it
    after the commit that removed their rows. Returns how many files were removed."""
    candidates = {p for p in paths if p}
    if not candidates:
        return 0
    removed = 0
    for relative in candidates - referenced_paths(store, candidates):
        path = store.data_dir / relative
        try:
            path.unlink()
            removed += 1
        except FileNotFoundError:
            pass
    return removed


def sweep_orphans(store: Store, *, grace_s: float) -> dict[str, int]:
    """Remove photo files no image row references and stray temporary files of interrupted
    writes (under the data dir and beside the index); returns the counts. An unreferenced file
    modified less than `grace_s` ago is kept (`orphans_kept_young`): it may be a photo another
    process has written and not committed yet; so is a temporary file of a writer in another pid
    namespace (`stray_temporaries`)."""
    images = store.data_dir / IMAGES_DIR
    referenced = referenced_paths(store)  # read before the files are listed: a later commit's file is young
    cutoff = time.time() - grace_s
    orphans = young = 0
    if images.is_dir():
        for path in images.rglob("*"):
            if path.name.startswith(".") or path.relative_to(store.data_dir).as_posix() in referenced:
                continue
            try:
                if not path.is_file():
                    continue
                if path.stat().st_mtime > cutoff:
                    young += 1
                    continue
                path.unlink()
                orphans += 1
            except FileNotFoundError:
                pass
    folders = {store.data_dir.resolve(), store.index_path.parent.resolve()}
    stray = {p for folder in folders for p in stray_temporaries(folder, grace_s=grace_s)}
    for path in stray:
        path.unlink(missing_ok=True)
    counts = {"orphan_photo_files": orphans, "orphans_kept_young": young, "temporary_files": len(stray)}
    if orphans or stray:
        log.info("removed %d orphan photo files and %d temporary files", orphans, len(stray))
    return counts
