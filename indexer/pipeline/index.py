"""`barkid index ...`: build a vocabulary, enroll photos, re-index after a model change.

    barkid index vocab TRAIN_PATH [--k 1000]    train, store and activate a BoW vocabulary from
                                                the photos under TRAIN_PATH (any layout below)
    barkid index enroll PATH [--hold-out N]     enroll photos; PATH is
                                                - a synth dataset (manifest.json + frame photos):
                                                  photos are cropped to the bark window with the
                                                  manifest's homographies first;
                                                - an aligned dataset (PATH/CropDataset/...);
                                                - a Bark-Id layout tree PATH/<surface_id>/*.jpg
                                                  (tree from the surface id prefix: EL-tree-5);
                                                - a folder of photos of one surface (named after
                                                  the folder, or --surface / --tree).
    barkid index reindex                        recompute every signature for the current model
                                                and vocabulary (BoW only when the model is the same)
    barkid index status                         counts, index, threshold

Common flags: --database-url, --data-dir (or BARKID_DATABASE_URL / BARKID_DATA_DIR),
--descriptor auto|sift|rootsift|deepbark|squeezebark, --precision int8|fp32, --weights-dir.
`enroll_demo_forest` is what the service runs on `make run` with an empty database.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from indexer.pipeline.datasets import MASK_SUFFIX, parse_surface_id

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")
DISTRACTOR_DIR = "distractors"
DEMO_VOCABULARY_K = 256


def demo_signature_conf(descriptor: str) -> Any:
    """The signature conf of the demo: the descriptor's preset (φ = 1, σ = 3, contrast threshold
    0.02). The demo's crops (~950 × 400 px) are like those the presets were chosen on (≈ 700 ×
    370), and the learned models were trained on keypoints detected so. Until session 3 the demo
    used σ = 1.6 at OpenCV's threshold, which found more keypoints than σ = 3 did then."""
    from indexer.core.signatures import preset

    return preset(descriptor)


# ------------------------------------------------------------------------------------ store


def open_store(database_url: str | None = None, data_dir: Path | str | None = None) -> Any:
    """The Store of the flags / environment: BARKID_DATABASE_URL, BARKID_DATA_DIR, else ./data
    and sqlite:///<data dir>/barkid.sqlite (the same defaults as the service). Migrates it."""
    from indexer.store.database import Store

    data = Path(data_dir or os.environ.get("BARKID_DATA_DIR") or "data")
    return Store(database_url or os.environ.get("BARKID_DATABASE_URL"), data)


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--database-url", help="SQLAlchemy URL (default: BARKID_DATABASE_URL or "
                                               "sqlite:///<data dir>/barkid.sqlite)")
    parser.add_argument("--data-dir", type=Path, help="data directory (default: BARKID_DATA_DIR or ./data)")
    parser.add_argument("--descriptor", default=os.environ.get("BARKID_DESCRIPTOR", "auto"),
                        choices=["auto", "sift", "rootsift", "deepbark", "squeezebark"],
                        help="descriptor backend; auto = the one the evaluation ranks first (DeepBark int8)")
    parser.add_argument("--precision", default=os.environ.get("BARKID_PRECISION", "int8"),
                        choices=["int8", "fp32"], help="ONNX model precision (learned descriptors)")
    parser.add_argument("--weights-dir", type=Path, help="folder of ONNX weights (default: shipped)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    from indexer.serving.identifier import GV_ALPHA, GV_RHO

    parser.add_argument("--gv-alpha", type=int, default=int(os.environ.get("BARKID_GV_ALPHA", GV_ALPHA)),
                        help=f"GV neighbours α, as the service runs (BARKID_GV_ALPHA, default {GV_ALPHA})")
    parser.add_argument("--gv-rho", type=float, default=float(os.environ.get("BARKID_GV_RHO", GV_RHO)),
                        help=f"GV share ρ, as the service runs (BARKID_GV_RHO, default {GV_RHO})")


# ------------------------------------------------------------------------------------ photos


@dataclass(frozen=True)
class PhotoItem:
    """One photo to enroll: file, optional bark mask, its surface label and tree reference."""

    path: Path
    surface_label: str
    tree_ref: str
    species: str | None = None
    mask_path: Path | None = None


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


def surface_to_tree_ref(surface_id: str) -> str:
    """Bark-Id naming: ``EL-tree-5_frame-1`` -> ``EL-tree-5`` (other names: the part before
    ``_frame``, else the whole name)."""
    return parse_surface_id(surface_id)[0]


def _photos(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES
                  and not p.stem.endswith(MASK_SUFFIX) and not p.name.startswith("."))


def _mask_of(photo: Path) -> Path | None:
    mask = photo.with_name(f"{photo.stem}{MASK_SUFFIX}.png")
    return mask if mask.is_file() else None


def _species(surface_id: str) -> str | None:
    family = parse_surface_id(surface_id)[1]
    return None if family == "unknown" else family


def crop_from_manifest(image: np.ndarray, homography_R_to_image: np.ndarray, quad_R: np.ndarray,
                       paint: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Crop a frame photo to its bark quad using the manifest's homography (no marker detection).

    image (H, W, 3) u8; homography 3×3 R -> photo; quad_R (4, 2) in R. Returns the bounding-box
    crop (h, w, 3) u8 with pixels outside the quad painted `paint`, and its mask (h, w) u8 255 = bark.
    The photo keeps its own rotation and perspective (as the thesis's crops).
    """
    import cv2

    from indexer.core.patches import apply_homography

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
    from tqdm import tqdm

    from indexer.pipeline.align import ReferenceFrame
    from indexer.core.imageio import read_image, write_jpeg, write_png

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
        write_png(target.with_name(f"{target.stem}{MASK_SUFFIX}.png"), mask)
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
    from indexer.pipeline.datasets import is_synth_manifest

    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file or folder")
    if path.is_file():
        label = surface or path.parent.name
        return [PhotoItem(path, label, tree or surface_to_tree_ref(label), _species(label), _mask_of(path))]
    if is_synth_manifest(path):
        crops = Path(data_dir or "data") / "crops" / path.resolve().name
        path = crop_synth_dataset(path, crops, progress=progress)
    elif (path / "CropDataset").is_dir():
        path = path / "CropDataset"
    items: list[PhotoItem] = []
    direct = _photos(path)
    if direct:
        label = surface or path.name
        items += [PhotoItem(p, label, tree or surface_to_tree_ref(label), _species(label), _mask_of(p))
                  for p in direct]
    for folder in sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if folder.name == DISTRACTOR_DIR:
            continue
        label = folder.name
        items += [PhotoItem(p, label, tree or surface_to_tree_ref(label), _species(label), _mask_of(p))
                  for p in _photos(folder)]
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


# ------------------------------------------------------------------------------------ enrollment


def enroll_items(identifier: Any, items: list[PhotoItem], *, progress: bool = True,
                 locations: dict[str, tuple[float, float]] | None = None) -> EnrollReport:
    """Create the trees / surfaces of `items` (when absent) and enroll each photo.

    locations: tree ref -> (lat, lon) for new trees. Photos already enrolled count as duplicates;
    a photo that fails (unreadable, ...) is reported and the run goes on.
    """
    from tqdm import tqdm

    from indexer.serving.identifier import DuplicateImage, get_or_create_surface, get_or_create_tree
    from indexer.core.imageio import ImageError, decode_image, read_mask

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
                image = decode_image(data, name=item.path.name)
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


def enroll_path(identifier: Any, path: Path, *, progress: bool = True, hold_out_per_surface: int = 0,
                surface: str | None = None, tree: str | None = None) -> EnrollReport:
    """Enroll a folder (one surface named after it), a synth dataset, an aligned dataset or a
    Bark-Id tree; `hold_out_per_surface` photos of each surface are left out (listed in the report)."""
    items = discover_photos(path, data_dir=identifier.store.data_dir, surface=surface, tree=tree,
                            progress=progress)
    kept, held = hold_out(items, hold_out_per_surface)
    report = enroll_items(identifier, kept, progress=progress)
    report.held_out = [i.path for i in held]
    return report


def train_vocabulary_from(items: list[PhotoItem], backend: Any, conf: Any, *, k: int = 1000,
                          seed: int = 0, progress: bool = True) -> Any:
    """A vocabulary of `k` words from the descriptors of the photos (their masks applied)."""
    from tqdm import tqdm

    from indexer.core.imageio import read_image, read_mask
    from indexer.core.signatures import compute_signature
    from indexer.core.vocabulary import train_vocabulary

    sets = []
    for item in tqdm(items, desc="vocabulary signatures", unit="photo", disable=not progress):
        mask = read_mask(item.mask_path) if item.mask_path is not None else None
        sets.append(compute_signature(read_image(item.path), mask, backend, conf).descriptors)
    total = sum(len(s) for s in sets)
    if total < k:
        raise ValueError(f"{total} descriptors from {len(items)} photos are too few for k={k} words; "
                         f"use more photos or a smaller --k")
    return train_vocabulary(sets, k=k, seed=seed, descriptor_model=backend.model_id)


# ------------------------------------------------------------------------------------ demo


@dataclass
class DemoForest:
    """The demo forest: what was enrolled and the held-out photos (for the README curl)."""

    trees: list[str]
    surfaces: list[str]
    enrolled_images: int
    held_out: dict[str, list[Path]]  # tree external_ref -> held-out photos (files on disk)
    novel: list[Path]  # photos of surfaces never enrolled, and distractors
    root: Path
    threshold: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {"trees": self.trees, "surfaces": self.surfaces, "enrolled_images": self.enrolled_images,
                "held_out": {k: [str(p) for p in v] for k, v in self.held_out.items()},
                "novel": [str(p) for p in self.novel], "root": str(self.root), "threshold": self.threshold}


# Made-up locations for the demo trees (a park in Québec City), ~100 m apart, so that lat/lon
# queries have something to filter.
DEMO_ORIGIN = (46.8030, -71.2245)


def enroll_demo_forest(store: Any, *, descriptor: str = "auto", precision: str = "int8",
                       weights_dir: Path | None = None, root: Path | None = None,
                       trees: int = 4, held_out_per_surface: int = 2, seed: int = 0,
                       size: tuple[int, int] = (1024, 768), gv_alpha: int | None = None,
                       gv_rho: float | None = None, progress: bool = True) -> DemoForest:
    """Synthesise a small forest, crop it, train a vocabulary, enroll all but the held-out photos.

    `trees` trees are enrolled (2 surfaces each, 12 photos per surface, `held_out_per_surface`
    of them kept out); one more tree and two distractors are rendered but never enrolled (novel
    photos). `root` (default <data dir>/demo) keeps the photos, and demo.json lists the held-out
    and novel ones (for the README's curl). The threshold is calibrated on them (1 % target),
    with the GV α and ρ the service runs (None: `indexer.serving.identifier`'s defaults).
    """
    from indexer.pipeline.calibrate import calibrate
    from indexer.serving.identifier import GV_ALPHA, GV_RHO, Identifier, resolve_backend, save_vocabulary
    from indexer.synth import SynthConf
    from indexer.synth import main as synth_main

    root = Path(root) if root is not None else Path(store.data_dir) / "demo"
    synth_dir, crops_dir = root / "synth", root / "crops"
    if not (synth_dir / "manifest.json").exists():
        synth_main(SynthConf(trees=trees + 1, seed=seed, distractors=2, size=size, progress=progress), synth_dir)
    crop_synth_dataset(synth_dir, crops_dir, progress=progress)
    items = discover_photos(crops_dir, progress=progress)
    manifest = json.loads((synth_dir / "manifest.json").read_text())
    render_order = list(dict.fromkeys(s["tree_id"] for s in manifest["surfaces"]))
    novel_tree = render_order[-1]
    enrolled_items = [i for i in items if i.tree_ref != novel_tree]
    kept, held = hold_out(enrolled_items, held_out_per_surface)
    backend = resolve_backend(descriptor, precision, weights_dir)
    conf = demo_signature_conf(backend.name)
    vocabulary = train_vocabulary_from(kept, backend, conf, k=DEMO_VOCABULARY_K, seed=seed, progress=progress)
    save_vocabulary(store, vocabulary, signature_conf=conf)
    identifier = Identifier.open(store, backend=backend, signature_conf=conf,
                                 gv_alpha=GV_ALPHA if gv_alpha is None else gv_alpha,
                                 gv_rho=GV_RHO if gv_rho is None else gv_rho)
    locations = {ref: (DEMO_ORIGIN[0] + 0.0009 * n, DEMO_ORIGIN[1] + 0.0004 * n)
                 for n, ref in enumerate(render_order)}
    report = enroll_items(identifier, kept, progress=progress, locations=locations)
    held_out: dict[str, list[Path]] = {}
    for item in held:
        held_out.setdefault(item.tree_ref, []).append(item.path)
    novel = [i.path for i in items if i.tree_ref == novel_tree]
    novel += sorted((crops_dir / DISTRACTOR_DIR).glob("*.jpg")) if (crops_dir / DISTRACTOR_DIR).is_dir() else []
    calibration = calibrate(identifier, [i.path for i in held], novel, progress=progress)
    demo = DemoForest(trees=sorted({i.tree_ref for i in kept}), surfaces=sorted({i.surface_label for i in kept}),
                      enrolled_images=report.enrolled, held_out=held_out, novel=novel, root=root,
                      threshold=calibration.threshold)
    (root / "demo.json").write_text(json.dumps(demo.to_json(), indent=2))
    return demo


# ------------------------------------------------------------------------------------ CLI


def main(conf: dict[str, Any], inputs: dict[str, Path], out: Path) -> Path:
    """Step form of `barkid index enroll`: conf {database_url, data_dir, descriptor, precision,
    weights_dir, hold_out}, inputs {"photos": path}; writes out/enroll_report.json."""
    store = open_store(conf.get("database_url"), conf.get("data_dir"))
    try:
        from indexer.serving.identifier import open_identifier

        identifier = open_identifier(store, conf.get("descriptor", "auto"), conf.get("precision", "int8"),
                                     conf.get("weights_dir"))
        report = enroll_path(identifier, Path(inputs["photos"]), progress=conf.get("progress", True),
                             hold_out_per_surface=int(conf.get("hold_out", 0)))
    finally:
        store.dispose()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    target = out / "enroll_report.json"
    target.write_text(json.dumps({"enrolled": report.enrolled, "duplicates": report.duplicates,
                                  "failed": report.failed, "held_out": [str(p) for p in report.held_out],
                                  "trees": report.trees, "surfaces": report.surfaces}, indent=2))
    return target


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    add_common_arguments(common)
    parser = argparse.ArgumentParser(prog="barkid index", description="Build a vocabulary, enroll photos, re-index.")
    commands = parser.add_subparsers(dest="command", required=True)
    vocab = commands.add_parser("vocab", parents=[common], help="train and activate a BoW vocabulary")
    vocab.add_argument("train_path", type=Path, help="photos to train on (any enroll layout)")
    vocab.add_argument("--k", type=int, default=1000, help="number of visual words (default 1000)")
    vocab.add_argument("--seed", type=int, default=0)
    vocab.add_argument("--phi", type=float, help="downsize factor φ (default: the descriptor's preset)")
    vocab.add_argument("--sigma", type=float, help="blur σ before detection (default: preset)")
    vocab.add_argument("--max-keypoints", type=int, help="γ, keypoints per photo (default: preset, 500)")
    enroll = commands.add_parser("enroll", parents=[common], help="enroll photos")
    enroll.add_argument("path", type=Path, help="synth dataset, aligned dataset, Bark-Id tree, folder or photo")
    enroll.add_argument("--hold-out", type=int, default=0, metavar="N",
                        help="leave the last N photos of each surface out (listed, for calibration)")
    enroll.add_argument("--surface", help="surface label for a folder / photo of one surface")
    enroll.add_argument("--tree", help="tree reference for all photos (default: from the surface id)")
    commands.add_parser("reindex", parents=[common], help="recompute signatures for the current model")
    commands.add_parser("status", parents=[common], help="print counts, index and threshold")
    demo = commands.add_parser("demo", parents=[common], help="enroll the synthetic demo forest")
    demo.add_argument("--trees", type=int, default=4)
    return parser


def cli(argv: list[str]) -> int:
    from indexer.serving.identifier import NotReady, open_identifier, resolve_backend, save_vocabulary
    from indexer.core.signatures import BackendUnavailable, preset

    parser = _parser()
    args = parser.parse_args(argv)
    progress = not args.no_progress
    if args.command == "vocab" and args.k < 2:
        parser.error(f"--k must be at least 2, got {args.k}")
    if args.command == "enroll" and args.hold_out < 0:
        parser.error(f"--hold-out must be >= 0, got {args.hold_out}")
    path = getattr(args, "train_path", None) or getattr(args, "path", None)
    if path is not None and not Path(path).exists():
        parser.error(f"{path}: no such file or folder")
    store = open_store(args.database_url, args.data_dir)
    try:
        if args.command == "vocab":
            backend = resolve_backend(args.descriptor, args.precision, args.weights_dir)
            conf = preset(backend.name, phi=args.phi, sigma=args.sigma, max_keypoints=args.max_keypoints)
            items = discover_photos(args.train_path, data_dir=store.data_dir, progress=progress)
            vocabulary = train_vocabulary_from(items, backend, conf, k=args.k, seed=args.seed, progress=progress)
            file = store.data_dir / "vocabularies" / f"{vocabulary.version}.npz"
            vocabulary.save(file)
            save_vocabulary(store, vocabulary, path=file, signature_conf=conf)
            print(f"vocabulary {vocabulary.version}: k={vocabulary.k} for {backend.model_id}, from "
                  f"{len(items)} photos; active. Run `barkid index reindex` if photos are already enrolled.")
            return 0
        if args.command == "demo":
            demo = enroll_demo_forest(store, descriptor=args.descriptor, precision=args.precision,
                                      weights_dir=args.weights_dir, trees=args.trees, gv_alpha=args.gv_alpha,
                                      gv_rho=args.gv_rho, progress=progress)
            print(json.dumps(demo.to_json(), indent=2))
            return 0
        identifier = open_identifier(store, args.descriptor, args.precision, args.weights_dir,
                                     gv_alpha=args.gv_alpha, gv_rho=args.gv_rho)
        if args.command == "enroll":
            report = enroll_path(identifier, args.path, progress=progress, hold_out_per_surface=args.hold_out,
                                 surface=args.surface, tree=args.tree)
            print(report.summary())
            for file, reason in report.failed:
                print(f"  failed: {file}: {reason}", file=sys.stderr)
            if report.held_out:
                print("held out:\n" + "\n".join(f"  {p}" for p in report.held_out))
            return 0 if not report.failed else 1
        if args.command == "reindex":
            counts = identifier.reindex(progress=progress)
            print("reindex: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
            return 0
        print(json.dumps(identifier.status(), indent=2))
        return 0
    except (NotReady, BackendUnavailable, ValueError) as error:
        print(f"barkid index {args.command}: {error}", file=sys.stderr)
        return 1
    finally:
        store.dispose()


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
