"""Enrolling discovered photos (`photos.PhotoItem`) through an `Identifier`, and training a
vocabulary on them: what `barkid index enroll` / `vocab` and the demo forest run."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from indexer.core.imageio import ImageError, decode_image, read_image, read_mask
from indexer.core.signatures import DescriptorBackend, SignatureConf, compute_signature
from indexer.core.vocabulary import Vocabulary, train_vocabulary
from indexer.pipeline.photos import PhotoItem, discover_photos, hold_out
from indexer.serving.catalogue_edits import get_or_create_surface, get_or_create_tree
from indexer.serving.errors import DuplicateImage
from indexer.serving.identifier import Identifier


@dataclass
class EnrollReport:
    """What an enrollment run did."""

    enrolled: int = 0
    duplicates: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)  # (file, reason)
    held_out: list[Path] = field(default_factory=list)
    trees: int = 0
    surfaces: int = 0
    image_ids: list[int] = field(default_factory=list)

    def summary(self) -> str:
        return (f"enrolled {self.enrolled} photos of {self.surfaces} surfaces on {self.trees} trees; "
                f"{self.duplicates} already enrolled, {len(self.failed)} failed, {len(self.held_out)} held out")


def enroll_items(identifier: Identifier, items: list[PhotoItem], *, progress: bool = True,
                 locations: dict[str, tuple[float, float]] | None = None) -> EnrollReport:
    """Create the trees / surfaces of `items` (when absent) and enroll each photo.

    locations: tree ref -> (lat, lon) for new trees. Photos already enrolled count as duplicates;
    a photo that fails (unreadable, ...) is reported and the run goes on.
    """
    report = EnrollReport()
    surfaces: dict[str, int] = {}
    trees: set[str] = set()
    with identifier.store.session() as session:
        for item in items:
            if item.surface_label in surfaces:
                continue
            lat, lon = (locations or {}).get(item.tree_ref, (None, None))
            tree_row = get_or_create_tree(session, item.tree_ref, species=item.species, latitude=lat, longitude=lon)
            surfaces[item.surface_label] = get_or_create_surface(session, tree_row, item.surface_label).id
            trees.add(item.tree_ref)
    report.trees, report.surfaces = len(trees), len(surfaces)
    with identifier.batch():
        for item in tqdm(items, desc="enroll", unit="photo", disable=not progress):
            try:
                data = item.path.read_bytes()
                image = decode_image(data, name=item.path.name, max_side=identifier.maker.conf.max_side)
                mask = read_mask(item.mask_path) if item.mask_path is not None else None
                image_id = identifier.enroll_image(surfaces[item.surface_label], data, item.path.name,
                                                   image=image, mask=mask)
            except DuplicateImage:
                report.duplicates += 1
            except (ImageError, ValueError, OSError) as error:
                report.failed.append((str(item.path), str(error)))
            else:
                report.enrolled += 1
                report.image_ids.append(image_id)
    return report


def enroll_path(identifier: Identifier, path: Path, *, progress: bool = True, hold_out_per_surface: int = 0,
                surface: str | None = None, tree: str | None = None) -> EnrollReport:
    """Enroll a folder (one surface named after it), a synth dataset, an aligned dataset or a
    Bark-Id tree; `hold_out_per_surface` photos of each surface are left out (listed in the report)."""
    items = discover_photos(path, data_dir=identifier.store.data_dir, surface=surface, tree=tree,
                            progress=progress)
    kept, held = hold_out(items, hold_out_per_surface)
    report = enroll_items(identifier, kept, progress=progress)
    report.held_out = [i.path for i in held]
    return report


def train_vocabulary_from(items: list[PhotoItem], backend: DescriptorBackend, conf: SignatureConf, *,
                          k: int = 1000, seed: int = 0, progress: bool = True) -> Vocabulary:
    """A vocabulary of `k` words from the descriptors of the photos (their masks applied)."""
    sets = []
    for item in tqdm(items, desc="vocabulary signatures", unit="photo", disable=not progress):
        mask = read_mask(item.mask_path) if item.mask_path is not None else None
        sets.append(compute_signature(read_image(item.path, max_side=conf.max_side), mask, backend, conf).descriptors)
    total = sum(len(s) for s in sets)
    if total < k:
        raise ValueError(f"{total} descriptors from {len(items)} photos are too few for k={k} words; "
                         f"use more photos or a smaller --k")
    return train_vocabulary(sets, k=k, seed=seed, descriptor_model=backend.model_id)
