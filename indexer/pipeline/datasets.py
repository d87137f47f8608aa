"""Evaluation datasets: which photos show which bark surface, and how surfaces are split.

Two layouts are read:
(a) a folder tree of cropped photos, the published CropDataset layout::

        ROOT/<surface_id>/<stem>.jpg          (also .jpeg / .png)
        ROOT/<surface_id>/<stem>_mask.png     optional bark mask (255 = bark)
        ROOT/distractors/**/*.jpg             optional extra negatives (no surface)

(b) the output folder of `barkid align` (``OUT/CropDataset/`` as in (a), plus ``OUT/splits.json``).

A surface id ``{EL|RP}-tree-{t}_frame-{f}`` gives the tree (``{EL|RP}-tree-{t}``) and the family
(EL = ``elm``, RP = ``redpine``); other names count as their own tree, of family ``unknown``
(or the prefix before the first ``-`` when there is one). Without a splits.json, surfaces are
split train / validation / test = 40 / 10 / 50 % per family (thesis §3.4: 80 / 20 / 100 of 200
surfaces), deterministically for a seed. Photos are never split from their surface.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
MASK_SUFFIX = "_mask"
DISTRACTORS = "distractors"
SPLIT_NAMES = ("train", "validation", "test")
DEFAULT_FRACTIONS = (0.4, 0.1, 0.5)
FAMILY_CODES = {"EL": "elm", "RP": "redpine"}
_SURFACE_RE = re.compile(r"^(?P<code>[A-Za-z]+)-tree-(?P<tree>[^_]+)_frame-(?P<frame>.+)$")


class DatasetError(ValueError):
    """The folder is not an evaluation dataset (what is wrong is in the message)."""


@dataclass(frozen=True)
class EvalItem:
    """One photo: its path, the surface it shows ('' for a distractor), tree, family, whether it
    is a distractor, and its mask (None = whole photo is bark)."""

    path: Path
    surface_id: str
    tree_id: str
    family: str
    is_distractor: bool = False
    mask_path: Path | None = None


@dataclass
class EvalDataset:
    """Photos of surfaces and distractors, and the surface splits.

    splits: {"train" | "validation" | "test": [surface ids]}; by_family: {family: [surface ids]}.
    """

    root: Path
    items: list[EvalItem]
    splits: dict[str, list[str]]
    by_family: dict[str, list[str]]
    layout: str = "crops"
    notes: list[str] = field(default_factory=list)

    @property
    def surfaces(self) -> list[str]:
        return sorted({i.surface_id for i in self.items if not i.is_distractor})

    @property
    def distractors(self) -> list[EvalItem]:
        return [i for i in self.items if i.is_distractor]

    def photos_of(self, surfaces: Iterable[str]) -> list[EvalItem]:
        """Photos of the given surfaces, in dataset order (surface, then file name)."""
        wanted = set(surfaces)
        unknown = wanted - set(self.surfaces)
        if unknown:
            raise DatasetError(f"unknown surfaces: {sorted(unknown)[:5]}")
        return [i for i in self.items if not i.is_distractor and i.surface_id in wanted]

    def split(self, name: str) -> list[str]:
        if name not in self.splits:
            raise DatasetError(f"no split {name!r}; this dataset has {sorted(self.splits)}")
        return list(self.splits[name])

    def family_of(self, surface_id: str) -> str:
        for item in self.items:
            if item.surface_id == surface_id:
                return item.family
        raise DatasetError(f"unknown surface {surface_id!r}")


def parse_surface_id(surface_id: str) -> tuple[str, str]:
    """surface id -> (tree id, family)."""
    match = _SURFACE_RE.match(surface_id)
    if match:
        code = match["code"]
        return f"{code}-tree-{match['tree']}", FAMILY_CODES.get(code.upper(), code.lower())
    if "_frame" in surface_id:
        tree = surface_id.split("_frame", 1)[0]
    else:
        tree = surface_id
    family = surface_id.split("-", 1)[0].lower() if "-" in surface_id else "unknown"
    return tree, family


def _images(folder: Path, recursive: bool = False) -> list[Path]:
    pattern = folder.rglob("*") if recursive else folder.iterdir()
    return sorted(p for p in pattern if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                  and not p.stem.endswith(MASK_SUFFIX) and not p.name.startswith("."))


def _mask_of(photo: Path) -> Path | None:
    mask = photo.with_name(f"{photo.stem}{MASK_SUFFIX}.png")
    return mask if mask.is_file() else None


def make_splits(surfaces: dict[str, str], fractions: tuple[float, float, float] = DEFAULT_FRACTIONS,
                seed: int = 0) -> dict[str, list[str]]:
    """Split surfaces (id -> family) into train / validation / test per family, deterministically.

    Each family keeps the same proportions; every split gets at least one surface of a family
    that has three or more, the test split first.
    """
    if len(fractions) != 3 or any(f < 0 for f in fractions) or not np.isclose(sum(fractions), 1.0):
        raise ValueError(f"split fractions must be three non-negative numbers summing to 1, got {fractions}")
    splits: dict[str, list[str]] = {name: [] for name in SPLIT_NAMES}
    families = sorted(set(surfaces.values()))
    for number, family in enumerate(families):
        ids = sorted(s for s, f in surfaces.items() if f == family)
        order = np.random.default_rng([seed, number]).permutation(len(ids))
        ids = [ids[i] for i in order]
        n = len(ids)
        n_test = int(round(fractions[2] * n))
        n_val = int(round(fractions[1] * n))
        if n >= 3:
            n_test = max(1, n_test) if fractions[2] > 0 else 0
            n_val = max(1, n_val) if fractions[1] > 0 else 0
            if fractions[0] > 0 and n_test + n_val >= n:
                n_val = max(0, n - n_test - 1)
        n_test = min(n_test, n)
        n_val = min(n_val, n - n_test)
        splits["test"] += ids[:n_test]
        splits["validation"] += ids[n_test:n_test + n_val]
        splits["train"] += ids[n_test + n_val:]
    return {name: sorted(ids) for name, ids in splits.items()}


def _read_splits(path: Path, known: set[str]) -> tuple[dict[str, list[str]], dict[str, list[str]] | None]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise DatasetError(f"cannot read {path}: {error}") from error
    splits = {}
    for name in SPLIT_NAMES:
        ids = data.get(name, [])
        if not isinstance(ids, list) or not all(isinstance(s, str) for s in ids):
            raise DatasetError(f"{path}: {name!r} must be a list of surface ids")
        missing = [s for s in ids if s not in known]
        if missing:
            raise DatasetError(f"{path}: {name!r} names surfaces without photos: {missing[:5]}")
        splits[name] = sorted(ids)
    by_family = data.get("by_family")
    if by_family is not None:
        by_family = {f: sorted(s for s in ids if s in known) for f, ids in by_family.items()}
    return splits, by_family


def load_dataset(path: str | Path, seed: int = 0,
                 fractions: tuple[float, float, float] = DEFAULT_FRACTIONS) -> EvalDataset:
    """Read a crop folder tree (a) or an aligned output folder (b); see the module notes."""
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f"{root} is not a folder")
    layout = "crops"
    crops = root
    splits_path = None
    if (root / "CropDataset").is_dir():
        layout, crops = "aligned", root / "CropDataset"
        splits_path = root / "splits.json" if (root / "splits.json").is_file() else None
    elif is_synth_manifest(root):
        raise DatasetError(
            f"{root} holds raw frame photos (a synth manifest): crop them first with "
            f"`barkid align {root} OUT`, then evaluate OUT"
        )
    items: list[EvalItem] = []
    surfaces: dict[str, str] = {}
    for folder in sorted(p for p in crops.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if folder.name == DISTRACTORS:
            continue
        photos = _images(folder)
        if not photos:
            continue
        tree, family = parse_surface_id(folder.name)
        surfaces[folder.name] = family
        items += [EvalItem(p, folder.name, tree, family, False, _mask_of(p)) for p in photos]
    if not surfaces:
        raise DatasetError(f"{crops} holds no <surface_id>/ folders of photos ({', '.join(IMAGE_SUFFIXES)})")
    notes: list[str] = []
    families = _distractor_families(root)
    if (crops / DISTRACTORS).is_dir():
        for photo in _images(crops / DISTRACTORS, recursive=True):
            family = families.get(photo.name, "unknown")
            items.append(EvalItem(photo, "", "", family, True, _mask_of(photo)))
    counts = {s: sum(1 for i in items if i.surface_id == s) for s in surfaces}
    if len(set(counts.values())) > 1:
        notes.append(f"surfaces hold different numbers of photos: {min(counts.values())}..{max(counts.values())}")
    by_family: dict[str, list[str]] | None = None
    if splits_path is not None:
        splits, by_family = _read_splits(splits_path, set(surfaces))
        notes.append(f"splits from {splits_path.name}")
    else:
        splits = make_splits(surfaces, fractions, seed)
        notes.append(f"splits made here: {fractions} per family, seed {seed}")
    if not by_family:
        by_family = {}
        for s, f in sorted(surfaces.items()):
            by_family.setdefault(f, []).append(s)
    return EvalDataset(root, items, splits, by_family, layout, notes)


def is_synth_manifest(root: Path) -> bool:
    """Whether `root` is a `barkid synth` output (raw frame photos + manifest.json)."""
    try:
        data = json.loads((root / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return isinstance(data, dict) and str(data.get("format", "")).startswith("barkid-synth")


def _distractor_families(root: Path) -> dict[str, str]:
    """Distractor file name -> family, from a synth manifest next to (or above) the crops."""
    for manifest in (root / "manifest.json", root.parent / "manifest.json"):
        if manifest.is_file():
            try:
                data = json.loads(manifest.read_text())
                return {Path(d["file"]).name: d.get("family", "unknown") for d in data.get("distractors", [])}
            except (OSError, json.JSONDecodeError, KeyError, TypeError):
                return {}
    return {}
