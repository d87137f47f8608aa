"""Evaluation datasets: which photos show which bark surface, and how surfaces are split.

Two layouts are read:
(a) a folder tree of cropped photos, the published CropDataset layout::

        ROOT/<surface_id>/<stem>.jpg          (also .jpeg / .png)
        ROOT/<surface_id>/<stem>_mask.png     optional bark mask (255 = bark)
        ROOT/distractors/**/*.jpg             optional extra negatives (no surface)

(b) the output folder of `barkid align` (``OUT/CropDataset/`` as in (a), plus ``OUT/splits.json``).

Surface ids give the tree and the family by the Bark-Id rules of `indexer.core.naming`
(``EL-tree-5_frame-2``: tree ``EL-tree-5``, family ``elm``). Without a splits.json, surfaces are
split train / validation / test = 40 / 10 / 50 % by tree within each family (thesis §3.4: 80 / 20 /
100 of 200 surfaces), deterministically for a seed: both surfaces of a tree share a split, and
photos are never split from their surface.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from indexer.core.naming import (
    DISTRACTOR_DIR,
    PHOTO_SUFFIXES,
    UNKNOWN_FAMILY,
    is_hidden,
    is_photo,
    mask_path,
    parse_surface_id,
)

SPLIT_NAMES = ("train", "validation", "test")
DEFAULT_FRACTIONS = (0.4, 0.1, 0.5)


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


def _images(folder: Path, recursive: bool = False) -> list[Path]:
    pattern = folder.rglob("*") if recursive else folder.iterdir()
    return sorted(p for p in pattern if p.is_file() and is_photo(p))


def _mask_of(photo: Path) -> Path | None:
    mask = mask_path(photo)
    return mask if mask.is_file() else None


def make_splits(surfaces: Iterable[tuple[str, str, str]],
                fractions: tuple[float, float, float] = DEFAULT_FRACTIONS, seed: int = 0) -> dict:
    """Split (surface_id, tree_id, family) rows by tree into train / validation / test: the
    splits.json of `barkid align`, and the evaluation's splits when a dataset has none.

    Trees are shuffled with `seed` within each family and each family is cut by `fractions`
    (largest remainder), so both surfaces of a tree share a split and each split keeps the
    family mix. With 3 trees or more, no split with a fraction > 0 is left empty (a tree moves
    from the largest split), so that small datasets can still train and validate. A dataset
    without tree ids gives each surface as its own tree.
    -> {"train" | "validation" | "test": sorted surface ids, "by_family": family -> surface ids,
    "seed", "fractions"}.
    """
    if len(fractions) != 3 or any(f < 0 for f in fractions) or not np.isclose(sum(fractions), 1.0):
        raise ValueError(f"split fractions must be three non-negative numbers summing to 1, got {fractions}")
    rng = np.random.default_rng(seed)
    trees: dict[str, dict[str, list[str]]] = {}
    by_family: dict[str, list[str]] = {}
    for surface_id, tree_id, family in surfaces:
        trees.setdefault(family, {}).setdefault(tree_id, []).append(surface_id)
        by_family.setdefault(family, []).append(surface_id)
    # assigned[name][family] = tree ids, in shuffled order
    assigned: dict[str, dict[str, list[str]]] = {name: {} for name in SPLIT_NAMES}
    for family in sorted(trees):
        tree_ids = sorted(trees[family])
        tree_ids = [tree_ids[i] for i in rng.permutation(len(tree_ids))]
        raw = np.asarray(fractions, np.float64) * len(tree_ids)
        counts = np.floor(raw).astype(int)
        for j in np.argsort(-(raw - counts), kind="stable")[: len(tree_ids) - counts.sum()]:
            counts[j] += 1
        bounds = np.r_[0, np.cumsum(counts)]
        for name, lo, hi in zip(SPLIT_NAMES, bounds[:-1], bounds[1:]):
            assigned[name][family] = tree_ids[lo:hi]
    size = lambda name: sum(len(t) for t in assigned[name].values())  # noqa: E731
    if sum(size(n) for n in SPLIT_NAMES) >= 3:
        for name, fraction in zip(SPLIT_NAMES, fractions):
            if fraction > 0 and size(name) == 0:
                donor = max((n for n in SPLIT_NAMES if n != name), key=lambda n: (size(n), -SPLIT_NAMES.index(n)))
                family = max(sorted(assigned[donor]), key=lambda f: len(assigned[donor][f]))
                assigned[name].setdefault(family, []).append(assigned[donor][family].pop())
    splits: dict = {name: sorted(sid for family, tree_ids in assigned[name].items() for tree in tree_ids
                                 for sid in trees[family][tree]) for name in SPLIT_NAMES}
    splits["by_family"] = {f: sorted(s) for f, s in sorted(by_family.items())}
    splits["seed"] = int(seed)
    splits["fractions"] = [float(f) for f in fractions]
    return splits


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
    surfaces: dict[str, tuple[str, str]] = {}  # surface id -> (tree id, family)
    for folder in sorted(p for p in crops.iterdir() if p.is_dir() and not is_hidden(p.name)):
        if folder.name == DISTRACTOR_DIR:
            continue
        photos = _images(folder)
        if not photos:
            continue
        tree, family = surfaces[folder.name] = parse_surface_id(folder.name)
        items += [EvalItem(p, folder.name, tree, family, False, _mask_of(p)) for p in photos]
    if not surfaces:
        raise DatasetError(f"{crops} holds no <surface_id>/ folders of photos ({', '.join(PHOTO_SUFFIXES)})")
    notes: list[str] = []
    families = _distractor_families(root)
    if (crops / DISTRACTOR_DIR).is_dir():
        for photo in _images(crops / DISTRACTOR_DIR, recursive=True):
            family = families.get(photo.name, UNKNOWN_FAMILY)
            items.append(EvalItem(photo, "", "", family, True, _mask_of(photo)))
    counts = {s: sum(1 for i in items if i.surface_id == s) for s in surfaces}
    if len(set(counts.values())) > 1:
        notes.append(f"surfaces hold different numbers of photos: {min(counts.values())}..{max(counts.values())}")
    by_family: dict[str, list[str]] | None = None
    if splits_path is not None:
        splits, by_family = _read_splits(splits_path, set(surfaces))
        notes.append(f"splits from {splits_path.name}")
    else:
        made = make_splits([(s, tree, family) for s, (tree, family) in surfaces.items()], fractions, seed)
        splits = {name: made[name] for name in SPLIT_NAMES}
        notes.append(f"splits made here: {fractions} by tree per family, seed {seed}")
    if not by_family:
        by_family = {}
        for s, (_, f) in sorted(surfaces.items()):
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
                return {Path(d["file"]).name: d.get("family", UNKNOWN_FAMILY) for d in data.get("distractors", [])}
            except (OSError, json.JSONDecodeError, KeyError, TypeError):
                return {}
    return {}
