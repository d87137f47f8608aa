"""`barkid index ...`: build a vocabulary, enroll photos, re-index after a model change.

    barkid index vocab TRAIN_DIR [--k 1000]     train + store + activate a BoW vocabulary
    barkid index enroll PATH                    a folder of photos (one surface), a synth
                                                manifest dataset, or a Bark-Id layout tree
                                                (PATH/<surface_id>/*.jpg, tree from the
                                                surface id prefix, e.g. EL-tree-5)
    barkid index reindex                        recompute every signature (model/vocab change)

Common flags: --database-url, --data-dir, --descriptor, --precision.
Also `enroll_demo_forest`, which the service runs on `make run` with an empty database.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class EnrollReport:
    """What an enrollment run did."""

    enrolled: int = 0
    duplicates: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)  # (file, reason)
    trees: int = 0
    surfaces: int = 0


@dataclass
class DemoForest:
    """The demo forest: what was enrolled and the held-out photos (for the README curl)."""

    trees: list[str]
    surfaces: list[str]
    enrolled_images: int
    held_out: dict[str, list[Path]]  # tree external_ref -> held-out photos (files on disk)
    novel: list[Path]  # photos of surfaces never enrolled
    root: Path


def surface_to_tree_ref(surface_id: str) -> str:
    """Bark-Id naming: ``EL-tree-5_frame-1`` -> ``EL-tree-5`` (the part before ``_``)."""
    raise NotImplementedError


def enroll_path(identifier: Any, path: Path, *, progress: bool = True,
                held_out: set[str] | None = None) -> EnrollReport:
    """Enroll a folder (one surface named after it), a synth manifest dataset or a Bark-Id tree."""
    raise NotImplementedError


def enroll_demo_forest(store: Any, *, descriptor: str = "sift", precision: str = "int8",
                       weights_dir: Path | None = None, root: Path | None = None,
                       trees: int = 4, surfaces_per_tree: int = 2, held_out_per_surface: int = 2,
                       seed: int = 0, progress: bool = True) -> DemoForest:
    """Synthesise a small forest, crop it, train a vocabulary, enroll all but the held-out photos.

    `root` (default: <store.data_dir>/demo) receives the synthetic photos; the held-out ones stay
    there for the README's curl. Calibrates the threshold on the held-out and novel photos.
    """
    raise NotImplementedError


def main(conf: dict[str, Any], inputs: dict[str, Path], out: Path) -> Path:
    raise NotImplementedError


def cli(argv: list[str]) -> int:
    raise NotImplementedError
