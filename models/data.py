"""Bark-Aligned data for training and export: the points of a surface split, their patch pairs.

DATA is the output of `barkid align`: DATA/BarkAligned/<surface_id>.npy, each (n, 12, 64, 64)
uint8 — n physical points of one bark surface, seen in its 12 photos — read memory-mapped;
DATA/splits.json with the "train" / "validation" / "test" lists of surface ids (and
"by_family"); DATA/alignment.json, the manifest, with the settings the patches were cut with.
Training may merge several DATA folders (`select_sources`), e.g. renders under different light.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from models.runtime import PATCH_SIZE, PATCHES_WHEN_UNRECORDED

# The patch settings of `data_patches` → their key in the `barkid align` manifest's "conf".
MANIFEST_PATCH_KEYS = {"mode": "patch_mode", "orientation": "orientation", "detect_sigma": "detect_sigma",
                       "detect_contrast": "detect_contrast", "detect_normalise": "detect_normalise"}


def load_surface(root: Path, surface: str) -> np.ndarray:
    """DATA/BarkAligned/<surface>.npy memory-mapped, checked to be (n, m≥2, 64, 64) uint8."""
    path = root / "BarkAligned" / f"{surface}.npy"
    if not path.is_file():
        raise FileNotFoundError(f"missing Bark-Aligned patches for surface {surface!r}: {path}")
    try:
        array = np.load(path, mmap_mode="r")
    except (ValueError, OSError) as error:
        raise ValueError(f"{path} is not a readable .npy array: {error}") from error
    if array.dtype != np.uint8 or array.ndim != 4 or array.shape[2:] != (PATCH_SIZE, PATCH_SIZE) or array.shape[1] < 2:
        raise ValueError(f"{path}: expected (n, 12, {PATCH_SIZE}, {PATCH_SIZE}) uint8 patches, "
                         f"got {array.shape} {array.dtype}")
    return array


class BarkAlignedPoints:
    """The points of some surfaces, read lazily from the memory-mapped Bark-Aligned arrays.

    root is the Bark-Aligned folder of every surface, or a list with each surface's own folder
    (surfaces of several `barkid align` outputs, whose ids may repeat across folders).
    Point k is (surface_index[k], point_index[k]); patches_per_point[k] is its number of photos.
    """

    def __init__(self, root: Path | list[Path], surfaces: list[str]) -> None:
        self.surfaces = list(surfaces)
        roots = list(root) if isinstance(root, (list, tuple)) else [root] * len(self.surfaces)
        if len(roots) != len(self.surfaces):
            raise ValueError(f"{len(roots)} folders for {len(self.surfaces)} surfaces")
        self.arrays = [load_surface(Path(folder), s) for folder, s in zip(roots, self.surfaces)]
        counts = np.array([a.shape[0] for a in self.arrays], np.int64)
        self.counts = counts
        self.surface_index = np.repeat(np.arange(len(counts)), counts)
        self.point_index = np.concatenate([np.arange(c) for c in counts]) if len(counts) else np.zeros(0, np.int64)
        self.patches_per_point = np.repeat([a.shape[1] for a in self.arrays], counts).astype(np.int64)

    def __len__(self) -> int:
        return int(self.counts.sum())

    def gather(self, points: np.ndarray, photos: np.ndarray) -> np.ndarray:
        """points (B,) global point ids, photos (B, k) photo indices → (B, k, 64, 64) uint8."""
        out = np.empty((len(points), photos.shape[1], PATCH_SIZE, PATCH_SIZE), np.uint8)
        for row, (k, which) in enumerate(zip(points, photos)):
            array = self.arrays[self.surface_index[k]]
            out[row] = array[self.point_index[k]][which]
        return out


def read_splits(root: Path) -> dict:
    """DATA/splits.json, checked to have "train" and "validation" lists of surface ids."""
    splits_path = Path(root) / "splits.json"
    if not splits_path.is_file():
        raise FileNotFoundError(f"{splits_path} not found: DATA must be the output of `barkid align`")
    try:
        splits = json.loads(splits_path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{splits_path} is not valid JSON: {error}") from error
    for key in ("train", "validation"):
        if not isinstance(splits.get(key), list):
            raise ValueError(f"{splits_path} has no {key!r} list of surface ids")
    return splits


def select_surfaces(root: Path, train_surfaces: list[str] | None = None,
                    family: str | None = None) -> tuple[list[str], list[str]]:
    """Training and validation surface ids from DATA/splits.json, `--family` and `--train-surfaces`.

    train_surfaces replaces the "train" list (it may not name a validation or test surface);
    family keeps only the surfaces of that family in both lists.
    """
    splits = read_splits(root)
    held_out = set(splits["validation"]) | set(splits.get("test", []))
    if train_surfaces:
        leaked = sorted(set(train_surfaces) & held_out)
        if leaked:
            raise ValueError(f"--train-surfaces include validation/test surfaces: {leaked[:5]}")
        train = list(dict.fromkeys(train_surfaces))
    else:
        train = list(splits["train"])
    validation = list(splits["validation"])
    if family is not None:
        families = splits.get("by_family") or {}
        if family not in families:
            raise ValueError(f"unknown family {family!r}; splits.json has {sorted(families)}")
        keep = set(families[family])
        train = [s for s in train if s in keep]
        validation = [s for s in validation if s in keep]
    if not train:
        raise ValueError("no training surfaces left after the split / family selection")
    if not validation:
        raise ValueError("no validation surfaces left after the split / family selection")
    return train, validation


def select_sources(roots: list[Path], train_surfaces: list[str] | None = None,
                   family: str | None = None) -> tuple[list[tuple[Path, str]], list[tuple[Path, str]]]:
    """Training and validation surfaces of one or several DATA folders, as (folder, surface id),
    in folder order: each folder's own "train" and "validation" splits (splits are by tree
    within a folder), merged.

    One folder: `select_surfaces`. Several: `train_surfaces` is refused (it names surfaces of one
    folder), and `family` keeps that family's surfaces of the folders that have it (an error only
    when none has).
    """
    roots = [Path(root) for root in roots]
    if not roots:
        raise ValueError("no DATA folder given")
    if len(roots) == 1:
        train, validation = select_surfaces(roots[0], train_surfaces, family)
        return [(roots[0], s) for s in train], [(roots[0], s) for s in validation]
    if train_surfaces:
        raise ValueError("--train-surfaces names the surfaces of one DATA folder; give a single DATA with it")
    if len({root.resolve() for root in roots}) != len(roots):
        raise ValueError(f"a DATA folder is given twice: {', '.join(map(str, roots))}")
    train: list[tuple[Path, str]] = []
    validation: list[tuple[Path, str]] = []
    families: set[str] = set()
    for root in roots:
        splits = read_splits(root)
        keep = None
        if family is not None:
            by_family = splits.get("by_family") or {}
            families.update(by_family)
            if family not in by_family:
                continue
            keep = set(by_family[family])
        train += [(root, s) for s in splits["train"] if keep is None or s in keep]
        validation += [(root, s) for s in splits["validation"] if keep is None or s in keep]
    if family is not None and family not in families:
        raise ValueError(f"unknown family {family!r}; the splits.json files have {sorted(families)}")
    if not train:
        raise ValueError("no training surfaces left after the split / family selection")
    if not validation:
        raise ValueError("no validation surfaces left after the split / family selection")
    return train, validation


def split_surfaces(data: Path, split: str) -> list[str]:
    """The surfaces DATA/splits.json lists under `split` that have a Bark-Aligned file; [] when
    there is no splits.json or no such list (export's checks then fall back or skip)."""
    splits_path = Path(data) / "splits.json"
    if not splits_path.is_file():
        return []
    listed = json.loads(splits_path.read_text()).get(split) or []
    return [s for s in listed if (Path(data) / "BarkAligned" / f"{s}.npy").is_file()]


def distinct_pairs(rng: np.random.Generator, photos_per_point: np.ndarray) -> np.ndarray:
    """For each point, two different photo indices drawn uniformly. (B,) → (B, 2) int64."""
    first = rng.integers(0, photos_per_point)
    second = rng.integers(0, photos_per_point - 1)
    second = second + (second >= first)
    return np.stack([first, second], axis=1)


def fixed_validation_pairs(points: BarkAlignedPoints, seed: int, limit: int | None) -> np.ndarray:
    """Two distinct photos of every validation point (or of `limit` points), chosen once.

    → (V, 2, 64, 64) uint8, the same for a given data set and seed.
    """
    rng = np.random.default_rng([seed, 7919])
    chosen = np.arange(len(points))
    if limit is not None and limit < len(points):
        chosen = np.sort(rng.choice(len(points), size=limit, replace=False))
    photos = distinct_pairs(rng, points.patches_per_point[chosen])
    return points.gather(chosen, photos)


class PairSampler:
    """Batches of `batch` distinct points, each with a random pair of its photos.

    The point order is a fresh permutation every epoch; an epoch's tail shorter than a batch is
    skipped so that no batch repeats a point (a repeated point would be its own negative).
    The whole state (rng, permutation, cursor) goes into the checkpoint.
    """

    def __init__(self, photos_per_point: np.ndarray, batch: int, seed: int) -> None:
        if batch < 2:
            raise ValueError(f"batch must be at least 2, got {batch}")
        if len(photos_per_point) < batch:
            raise ValueError(f"batch {batch} needs at least {batch} training points, "
                             f"the training surfaces have {len(photos_per_point)}")
        self.photos_per_point = photos_per_point
        self.batch = batch
        self.rng = np.random.default_rng([seed, 104729])
        self.epoch = 0
        self.permutation = self.rng.permutation(len(photos_per_point))
        self.cursor = 0

    def next(self) -> tuple[np.ndarray, np.ndarray]:
        """→ points (B,), photos (B, 2)."""
        if self.cursor + self.batch > len(self.permutation):
            self.epoch += 1
            self.permutation = self.rng.permutation(len(self.photos_per_point))
            self.cursor = 0
        points = self.permutation[self.cursor:self.cursor + self.batch]
        self.cursor += self.batch
        return points, distinct_pairs(self.rng, self.photos_per_point[points])

    def state(self) -> dict:
        return {"rng": self.rng.bit_generator.state, "epoch": self.epoch,
                "permutation": self.permutation.copy(), "cursor": self.cursor}

    def load_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]
        self.epoch = int(state["epoch"])
        self.permutation = np.asarray(state["permutation"])
        self.cursor = int(state["cursor"])


def data_patches(data: Path) -> dict:
    """{"mode", "orientation", "detect_sigma", "detect_contrast", "detect_normalise"} of the Bark-Aligned patches in
    DATA, from the `barkid align` manifest DATA/alignment.json (`PATCHES_WHEN_UNRECORDED` for the
    keys a manifest lacks; the current defaults when there is no manifest, e.g. hand-made
    arrays)."""
    manifest = Path(data) / "alignment.json"
    if not manifest.is_file():
        return {"mode": "oriented", "orientation": "keypoint", "detect_sigma": None, "detect_contrast": None,
                "detect_normalise": None}
    conf = json.loads(manifest.read_text()).get("conf") or {}
    return {key: conf.get(manifest_key, PATCHES_WHEN_UNRECORDED[key])
            for key, manifest_key in MANIFEST_PATCH_KEYS.items()}
