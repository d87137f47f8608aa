"""The photos `barkid index` enrolls, and where they belong (surface label, tree reference).

Layouts read by `discover_photos`:

- a synth dataset (manifest.json + frame photos): photos are cropped to the bark window with the
  manifest's homographies first (`crop_synth_dataset`);
- an aligned dataset (PATH/CropDataset/...);
- a Bark-Id layout tree PATH/<surface_id>/*.jpg (tree from the surface id prefix: EL-tree-5);
- a folder of photos of one surface (named after the folder, or the given surface / tree).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from indexer.core.imageio import read_image, write_jpeg, write_png
from indexer.core.naming import DISTRACTOR_DIR, is_hidden, is_photo, mask_path, surface_species, surface_to_tree_ref
from indexer.core.patches import apply_homography
from indexer.pipeline.align import ReferenceFrame
from indexer.pipeline.evaluation.datasets import is_synth_manifest


@dataclass(frozen=True)
class PhotoItem:
    """One photo to enroll: file, optional bark mask, its surface label and tree reference."""

    path: Path
    surface_label: str
    tree_ref: str
    species: str | None = None
    mask_path: Path | None = None


def _photos(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and is_photo(p))


def _mask_of(photo: Path) -> Path | None:
    mask = mask_path(photo)
    return mask if mask.is_file() else None


def _item(photo: Path, label: str, tree: str | None) -> PhotoItem:
    """The item of one photo of surface `label` (tree: `tree`, else the surface's Bark-Id tree)."""
    return PhotoItem(photo, label, tree or surface_to_tree_ref(label), surface_species(label), _mask_of(photo))


def crop_from_manifest(image: np.ndarray, homography_R_to_image: np.ndarray, quad_R: np.ndarray,
                       paint: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Crop a frame photo to its bark quad using the manifest's homography (no marker detection).

    image (H, W, 3) u8; homography 3×3 R -> photo; quad_R (4, 2) in R. Returns the bounding-box
    crop (h, w, 3) u8 with pixels outside the quad painted `paint`, and its mask (h, w) u8 255 = bark.
    The photo keeps its own rotation and perspective (as the thesis's crops).
    """
    quad = apply_homography(np.asarray(quad_R, np.float32), np.asarray(homography_R_to_image, np.float64))
    h, w = image.shape[:2]
    x0, y0 = np.floor(quad.min(0)).astype(int)
    x1, y1 = np.ceil(quad.max(0)).astype(int)
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
    if x1 - x0 < 16 or y1 - y0 < 16:
        raise ValueError("the bark window is (almost) outside the photo")
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillConvexPoly(mask, np.round(quad - [x0, y0]).astype(np.int32), 255)
    crop = image[y0:y1, x0:x1].copy()
    crop[mask == 0] = paint
    return crop, mask


def crop_synth_dataset(root: Path, out: Path, *, progress: bool = True) -> Path:
    """Crop every photo of a synth dataset with its manifest into out/<surface_id>/ (+ masks);
    distractors are copied to out/distractors/. Skips photos already cropped. Returns out."""
    manifest = json.loads((root / "manifest.json").read_text())
    frame = ReferenceFrame.from_manifest(manifest["reference_frame"])
    quad_R = frame.inset_quad(frame.margin_for(None))
    jobs = [(s, im) for s in manifest["surfaces"] for im in s["images"]]
    for surface, entry in tqdm(jobs, desc="crop", unit="photo", disable=not progress):
        target = out / surface["surface_id"] / Path(entry["file"]).name
        if target.exists():
            continue
        crop, mask = crop_from_manifest(read_image(root / entry["file"]), np.asarray(entry["H_R_to_image"]), quad_R)
        target.parent.mkdir(parents=True, exist_ok=True)
        write_jpeg(target, crop, quality=95)
        write_png(mask_path(target), mask)
    for distractor in manifest.get("distractors", []):
        target = out / DISTRACTOR_DIR / Path(distractor["file"]).name
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes((root / distractor["file"]).read_bytes())
    return out


def discover_photos(path: Path, *, data_dir: Path | None = None, surface: str | None = None,
                    tree: str | None = None, progress: bool = True) -> list[PhotoItem]:
    """The photos under `path` with their surface and tree (see the module docstring for layouts).

    A synth dataset is cropped first into <data_dir>/crops/<name>/. Distractors are never returned.
    Raises ValueError when `path` holds no photos.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file or folder")
    if path.is_file():
        label = surface or path.parent.name
        return [_item(path, label, tree)]
    if is_synth_manifest(path):
        crops = Path(data_dir or "data") / "crops" / path.resolve().name
        path = crop_synth_dataset(path, crops, progress=progress)
    elif (path / "CropDataset").is_dir():
        path = path / "CropDataset"
    items: list[PhotoItem] = []
    direct = _photos(path)
    if direct:
        label = surface or path.name
        items += [_item(p, label, tree) for p in direct]
    for folder in sorted(p for p in path.iterdir() if p.is_dir() and not is_hidden(p.name)):
        if folder.name == DISTRACTOR_DIR:
            continue
        label = folder.name
        items += [_item(p, label, tree) for p in _photos(folder)]
    if not items:
        raise ValueError(f"{path}: no photos found (expected *.jpg / *.png, or <surface_id>/*.jpg)")
    return items


def hold_out(items: list[PhotoItem], per_surface: int) -> tuple[list[PhotoItem], list[PhotoItem]]:
    """(kept, held out): the last `per_surface` photos (by file name) of each surface held out."""
    if per_surface <= 0:
        return list(items), []
    by_surface: dict[str, list[PhotoItem]] = {}
    for item in items:
        by_surface.setdefault(item.surface_label, []).append(item)
    kept, held = [], []
    for photos in by_surface.values():
        photos = sorted(photos, key=lambda i: i.path.name)
        n = min(per_surface, len(photos) - 1)
        kept += photos[: len(photos) - n]
        held += photos[len(photos) - n:]
    return kept, held
