"""`barkid align` (thesis §2.4–2.6): photos of bark inside the marker frame -> cropped bark images
(the published "CropDataset" layout, with bark masks) and Bark-Aligned patch tuples for training.

Per photo (`align_photo`):
1. the four ArUco markers are found and each reduced to one centre (`indexer.pipeline.markers`);
   a photo that misses one after every retry is reported by name with the reason and skipped;
2. H_i (reference frame R -> photo) by `cv2.findHomography` on the four marker centres;
3. the inset bark quad (the marker rectangle of R shrunk by a margin) is carried into the photo,
   the photo is cropped to the quad's bounding box, optionally downsized by φ (the homography is
   rescaled with it, markers are detected at full resolution), and every pixel outside the quad
   is painted one colour; the mask says which pixels are bark.

Per surface, the aligned photos' Bark-Aligned tuples are cut by `indexer.pipeline.bark_aligned`.
The alignment itself comes only from detected markers: a synthetic manifest is read for the
frame's geometry (R), tree / family ids and distractors, never for poses. Surfaces are split by
tree (`indexer.pipeline.evaluation.datasets.make_splits`) into OUT/splits.json, written last
(durably, after alignment.json and the contact sheet): a reader that waits on it finds the run whole.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from indexer import MAX_IMAGE_PIXELS  # noqa: F401  (sets the OpenCV decode limit before cv2)
from indexer.core.files import write_durable
from indexer.core.frame import load_frame
from indexer.core.imageio import ImageError, read_image, write_jpeg, write_png
from indexer.core.naming import (
    DISTRACTOR_DIR,
    is_hidden,
    mask_path,
    surface_family,
    surface_to_tree_ref,
)
from indexer.core.patches import ORIENTATIONS, PATCH_MODES, PATCH_SIZE, apply_homography
from indexer.pipeline.align_conf import AlignConf
from indexer.pipeline.align_report import inspect_photo, problem, reprojection_px, write_contact_sheet, write_thumbnails
from indexer.pipeline.bark_aligned import bark_aligned, example_figure
from indexer.pipeline.evaluation.datasets import make_splits
from indexer.pipeline.markers import (
    MARKER_CENTRES,
    MARKER_IDS,
    MarkerResult,
    ReferenceFrame,
    clockwise_order,
    detect_markers,
    quad_orientation,
)

log = logging.getLogger(__name__)

ALIGNMENT_FORMAT = "barkid-align/1"
# R's resolution for real photos: about what a 4160 × 3120 phone photo of the frame shows, divided
# by φ, so that R's pixels are about the crops' pixels (the 32 px spacing is meant in patch pixels).
DEFAULT_PHOTO_PX_PER_CM = 36.0
FRAME_FILE = "frame.json"  # IN/frame.json, when there, says which frame the photos show


# --------------------------------------------------------------------------------------------
# One photo: markers -> homography -> crop, paint, mask
# --------------------------------------------------------------------------------------------


class AlignError(ValueError):
    """A photo cannot be aligned (markers missing, inconsistent layout, bark outside the photo);
    markers: what detection found, for the contact sheet."""

    def __init__(self, message: str, markers: MarkerResult | None = None):
        super().__init__(message)
        self.markers = markers


@dataclass
class AlignedPhoto:
    """crop (h, w, 3) uint8 BGR painted outside the bark; mask (h, w) uint8 255 = bark;
    H_R_to_photo, H_R_to_crop (3, 3); crop_box (x0, y0, x1, y1) in the photo; mirrored: the
    markers turn the other way round than in R; crop_px_per_cm: the crop's resolution at the
    centre of the bark; reprojection_px: RMS of the 16 marker corners against R's through H."""

    crop: np.ndarray
    mask: np.ndarray
    H_R_to_photo: np.ndarray
    H_R_to_crop: np.ndarray
    crop_box: tuple[int, int, int, int]
    markers: MarkerResult
    mirrored: bool = False
    crop_px_per_cm: float = 0.0
    reprojection_px: float | None = None


def align_photo(image: np.ndarray, frame: ReferenceFrame, quad_R: np.ndarray, conf: AlignConf,
                name: str = "photo") -> AlignedPhoto:
    """Align one photo (H, W, 3) uint8 BGR. Raises AlignError with the reason."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    markers = detect_markers(grey, conf.marker_centre)
    if markers.missing:
        found = sorted(markers.centres)
        raise AlignError(
            f"{name}: marker(s) {', '.join(map(str, markers.missing))} not found "
            f"(found {found if found else 'none'}) after tries: {', '.join(markers.tries)}", markers)
    photo_centres = np.array([markers.centres[i] for i in MARKER_IDS], np.float64)
    order = clockwise_order(frame.marker_centres)  # the frame's corners in turning order
    turn = quad_orientation(photo_centres[order])
    if turn == 0:
        raise AlignError(f"{name}: the four markers do not form a convex quadrilateral "
                         f"(ids 0..3 at {np.round(photo_centres, 1).tolist()})", markers)
    mirrored = turn != quad_orientation(frame.marker_centres[order])
    H, _ = cv2.findHomography(frame.marker_centres, photo_centres, 0)
    if H is None or not np.all(np.isfinite(H)):
        raise AlignError(f"{name}: no homography from the marker centres", markers)
    height, width = grey.shape
    quad = apply_homography(quad_R, H).astype(np.float64)
    x0, y0 = np.floor(quad.min(0)).astype(int)
    x1, y1 = np.ceil(quad.max(0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if x1 - x0 < 8 or y1 - y0 < 8:
        raise AlignError(f"{name}: the bark quad lies outside the photo", markers)
    crop = image[y0:y1, x0:x1]
    to_crop = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
    if conf.downsize != 1.0:
        h, w = crop.shape[:2]
        new_w, new_h = max(1, round(w / conf.downsize)), max(1, round(h / conf.downsize))
        crop = cv2.resize(crop, (new_w, new_h), interpolation=cv2.INTER_AREA)
        sx, sy = new_w / w, new_h / h  # cv2.resize maps pixel centres: x' = (x + .5) s - .5
        to_crop = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]]) @ to_crop
    else:
        crop = crop.copy()
    H_crop = to_crop @ H
    H_crop /= H_crop[2, 2]
    mask = np.zeros(crop.shape[:2], np.uint8)
    poly = np.round(apply_homography(quad_R, H_crop).astype(np.float64) * 16).astype(np.int32)
    cv2.fillConvexPoly(mask, poly, 255, lineType=cv2.LINE_8, shift=4)
    if not mask.any():
        raise AlignError(f"{name}: the bark quad lies outside the photo", markers)
    crop[mask == 0] = conf.paint_bgr
    return AlignedPhoto(crop, mask, H / H[2, 2], H_crop, (int(x0), int(y0), int(x1), int(y1)), markers,
                        mirrored, frame.px_per_cm * local_scale(H_crop, quad_R.mean(0)),
                        reprojection_px(frame, markers, H / H[2, 2]))


def local_scale(homography: np.ndarray, point: np.ndarray) -> float:
    """How many target pixels one source pixel spans at `point` (2,): sqrt |det J|."""
    p = np.asarray(point, np.float64)
    ends = apply_homography(np.array([p, p + [1.0, 0.0], p + [0.0, 1.0]]), homography).astype(np.float64)
    u, v = ends[1] - ends[0], ends[2] - ends[0]
    return float(np.sqrt(abs(u[0] * v[1] - u[1] * v[0])))


# --------------------------------------------------------------------------------------------
# Dataset discovery
# --------------------------------------------------------------------------------------------


@dataclass
class SurfacePhotos:
    """A surface's folder of photos under IN: its id, tree and family, and its visible files."""

    surface_id: str
    tree_id: str
    family: str
    folder: Path
    files: list[Path]


def _visible_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and not is_hidden(p.name))


def discover(inputs: Path) -> tuple[list[SurfacePhotos], list[Path], dict, ReferenceFrame | None]:
    """Surfaces, distractor files, the manifest (or {}) and the manifest's R (or None)."""
    if not inputs.is_dir():
        raise ValueError(f"{inputs}: not a folder")
    manifest: dict = {}
    frame: ReferenceFrame | None = None
    manifest_path = inputs / "manifest.json"
    ids: dict[str, tuple[str, str]] = {}
    if manifest_path.exists():
        try:
            manifest = json.loads(manifest_path.read_text())
            frame = ReferenceFrame.from_manifest(manifest["reference_frame"])
            ids = {s["surface_id"]: (s["tree_id"], s["family"]) for s in manifest.get("surfaces", [])}
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{manifest_path}: not a usable manifest ({error})") from None
    surfaces = []
    for folder in sorted(p for p in inputs.iterdir() if p.is_dir()):
        if folder.name == DISTRACTOR_DIR or is_hidden(folder.name):
            continue
        files = _visible_files(folder)
        if not files:
            continue
        tree_id, family = ids.get(folder.name, (surface_to_tree_ref(folder.name), surface_family(folder.name)))
        surfaces.append(SurfacePhotos(folder.name, tree_id, family, folder, files))
    if manifest.get("distractors"):
        distractors = [inputs / d["file"] for d in manifest["distractors"]]
    elif (inputs / DISTRACTOR_DIR).is_dir():
        distractors = _visible_files(inputs / DISTRACTOR_DIR)
    else:
        distractors = []
    return surfaces, distractors, manifest, frame


# --------------------------------------------------------------------------------------------
# The step
# --------------------------------------------------------------------------------------------


def main(conf: AlignConf, inputs: Path, out: Path) -> Path:
    """Align every photo under `inputs`, write CropDataset, BarkAligned, alignment.json,
    splits.json and aligned_example.png under `out`. Returns `out`."""
    inputs, out = Path(inputs), Path(out)
    surfaces, distractors, manifest, frame = discover(inputs)
    if not surfaces:
        raise ValueError(f"{inputs}: no surface folders with photos (expected IN/<surface_id>/*.jpg)")
    if out.resolve() == inputs.resolve() or inputs.resolve() in out.resolve().parents:
        raise ValueError(f"{out}: the output folder must not be the input folder or inside it")
    if frame is not None and conf.frame is not None:
        raise ValueError(f"{inputs}: its manifest.json defines the frame; --frame is for photos without one")
    if frame is None:
        spec = load_frame(conf.frame or (inputs / FRAME_FILE if (inputs / FRAME_FILE).is_file() else "thesis"))
        frame = ReferenceFrame.from_spec(spec, conf.px_per_cm or DEFAULT_PHOTO_PX_PER_CM / conf.downsize)
    elif conf.px_per_cm is not None:
        frame = frame.rescaled(conf.px_per_cm)
    margin_cm = frame.margin_for(conf.margin_cm)
    quad_R = frame.inset_quad(margin_cm)
    crop_root, aligned_root = out / "CropDataset", out / "BarkAligned"
    # splits.json is written last: its presence says the run is complete (a reader waits on it),
    # so an earlier run's goes first.
    (out / "splits.json").unlink(missing_ok=True)
    (aligned_root / "points").mkdir(parents=True, exist_ok=True)
    crop_root.mkdir(parents=True, exist_ok=True)

    started = time.perf_counter()
    job = partial(process_surface, frame=frame, quad_R=quad_R, conf=conf, strict_chirality=bool(manifest),
                  crop_root=crop_root, aligned_root=aligned_root)
    photos_json, surfaces_json, failures, example = _align_surfaces(surfaces, job, conf)

    distractors_json = _copy_distractors(distractors, inputs, crop_root / DISTRACTOR_DIR, manifest, failures)
    usable = [(sid, i["tree_id"], i["family"]) for sid, i in surfaces_json.items() if i["n_points"] > 0]
    splits = make_splits(usable, conf.split, conf.seed)
    if example is not None:
        example_figure(out / "aligned_example.png", *example, mode=conf.patch_mode)

    summary = _summary(photos_json, surfaces_json, distractors_json, usable, frame, started, failures)
    alignment = {
        "format": ALIGNMENT_FORMAT, "input": str(inputs),
        # which generator rendered a synthetic forest; a held-out one is refused to training,
        # vocabularies and calibration (models.held_out)
        "source": {"generator": manifest.get("generator"), "held_out": bool(manifest.get("held_out"))},
        "conf": {**asdict(conf), "margin_cm_used": margin_cm},
        "reference_frame": {**frame.to_json(), "inset_quad": quad_R.tolist()},
        "patch_size": PATCH_SIZE, "photos": photos_json, "surfaces": surfaces_json,
        "distractors": distractors_json, "summary": summary,
    }
    write_durable(out / "alignment.json", json.dumps(alignment, indent=1).encode())
    write_contact_sheet(out)
    write_durable(out / "splits.json", json.dumps(splits, indent=1).encode())  # last: the run is complete
    return out


def _align_surfaces(surfaces: list[SurfacePhotos], job, conf: AlignConf) -> tuple[list[dict], dict[str, dict],
                                                                                 list[str], tuple | None]:
    """`job` (`process_surface` with the frame bound) on every surface, in `conf.workers`
    processes: the photo entries, the surface entries by id, the failure reasons, and the first
    example figure's data."""
    photos_json: list[dict] = []
    surfaces_json: dict[str, dict] = {}
    failures: list[str] = []
    example: tuple | None = None
    with tqdm(total=sum(len(s.files) for s in surfaces), desc="align", unit="photo",
              disable=not conf.progress) as bar:
        if conf.workers == 1:
            results = (job(surface, progress=bar.update) for surface in surfaces)
        else:
            # spawn, not fork: a forked child inherits locks held by the parent's other threads
            # (BLAS, onnxruntime, a server's threads) and can hang forever (seen in the test run).
            pool = ProcessPoolExecutor(max_workers=conf.workers, initializer=cv2.setNumThreads, initargs=(1,),
                                       mp_context=multiprocessing.get_context("spawn"))
            results = pool.map(job, surfaces)
        try:
            for surface, (entries, info, surface_example) in zip(surfaces, results):
                if conf.workers != 1:
                    bar.update(len(surface.files))
                bar.set_postfix_str(surface.surface_id)
                for entry in entries:
                    if entry["status"] != "ok":
                        log.warning("%s", entry["reason"])
                        failures.append(entry["reason"])
                if "reason" in info:
                    log.warning("%s: %s", surface.surface_id, info["reason"])
                photos_json.extend(entries)
                surfaces_json[surface.surface_id] = info
                if example is None and surface_example is not None:
                    example = surface_example
        finally:
            if conf.workers != 1:
                pool.shutdown(cancel_futures=True)
    return photos_json, surfaces_json, failures, example


def _summary(photos_json: list[dict], surfaces_json: dict[str, dict], distractors_json: list[dict],
             usable: list, frame: ReferenceFrame, started: float, failures: list[str]) -> dict:
    """The counts, scales and timings alignment.json sums up."""
    ok = sum(p["status"] == "ok" for p in photos_json)
    points = [i["n_points"] for i in surfaces_json.values()]
    scales = [p["crop_px_per_cm"] for p in photos_json if p["status"] == "ok"]
    summary = {
        "photos": len(photos_json), "photos_ok": ok, "photos_failed": len(photos_json) - ok,
        "surfaces": len(surfaces_json), "surfaces_with_points": len(usable),
        "points_per_surface": {sid: i["n_points"] for sid, i in surfaces_json.items()},
        "points_min": min(points), "points_median": float(np.median(points)), "points_max": max(points),
        "crop_px_per_cm_median": round(float(np.median(scales)), 2) if scales else None,
        "R_px_per_cm": frame.px_per_cm,
        "distractors": sum(d["status"] == "ok" for d in distractors_json),
        "seconds": round(time.perf_counter() - started, 2),
        "seconds_per_surface": round(float(np.median([i["seconds"] for i in surfaces_json.values()])), 2),
        "cpu_seconds_per_surface": round(float(np.median([i["cpu_seconds"] for i in surfaces_json.values()])), 2),
        "failures": failures,
    }
    return summary


def process_surface(surface: SurfacePhotos, frame: ReferenceFrame, quad_R: np.ndarray, conf: AlignConf,
                    strict_chirality: bool, crop_root: Path, aligned_root: Path,
                    progress=lambda n: None) -> tuple[list[dict], dict, tuple | None]:
    """Align one surface and write its crops, masks and Bark-Aligned files.
    -> (alignment.json entry per file, the surface's entry, the example figure's data or None)."""
    t0, c0 = time.perf_counter(), time.process_time()
    entries, aligned = _align_surface(surface, frame, quad_R, conf, strict_chirality, progress,
                                      report_root=crop_root.parent / "contact")
    folder = crop_root / surface.surface_id
    folder.mkdir(exist_ok=True)
    greys, masks, homs, stems = [], [], [], []
    for entry, photo in zip(entries, aligned):
        stem = Path(entry["file"]).stem
        crop_path = folder / f"{stem}.jpg"
        if photo is None:
            if not any(e["status"] == "ok" and Path(e["file"]).stem == stem for e in entries):
                for stale in (crop_path, mask_path(crop_path)):
                    stale.unlink(missing_ok=True)  # left by an earlier run
            continue
        write_jpeg(crop_path, photo.crop, conf.jpeg_quality)
        write_png(mask_path(crop_path), photo.mask)
        greys.append(cv2.cvtColor(photo.crop, cv2.COLOR_BGR2GRAY))
        masks.append(photo.mask)
        homs.append(photo.H_R_to_crop)
        stems.append(stem)
    del aligned
    info: dict = {"tree_id": surface.tree_id, "family": surface.family, "photos": stems,
                  "n_points": 0, "bark_aligned": None}
    target = aligned_root / f"{surface.surface_id}.npy"
    points_target = aligned_root / "points" / f"{surface.surface_id}.npy"
    example = None
    if len(greys) >= 2:
        result = bark_aligned(greys, masks, homs, conf)
        np.save(target, result.patches)
        np.save(points_target, result.points)
        info.update(n_points=len(result.points), bark_aligned=f"BarkAligned/{surface.surface_id}.npy",
                    stats=result.stats)
        if len(result.points):
            example = (surface.surface_id, result.patches[0], result.points[0], result.frames[0], homs, stems)
    else:
        info["reason"] = f"only {len(greys)} photo(s) aligned; Bark-Aligned needs at least 2"
        target.unlink(missing_ok=True)
        points_target.unlink(missing_ok=True)
    info["seconds"] = round(time.perf_counter() - t0, 3)
    info["cpu_seconds"] = round(time.process_time() - c0, 3)  # all threads of this process
    return entries, info, example


def _align_surface(surface: SurfacePhotos, frame: ReferenceFrame, quad_R: np.ndarray, conf: AlignConf,
                   strict_chirality: bool, progress=lambda n: None,
                   report_root: Path | None = None) -> tuple[list[dict], list[AlignedPhoto | None]]:
    """Align the photos of one surface (in memory). -> one alignment.json entry per file and the
    aligned photo (or None). The markers of every photo must turn the same way as R's
    (`strict_chirality`, known frame) or as most photos of the surface (unknown real frame).
    With report_root, each entry gets its checks and thumbnails (`align_report`) there."""
    entries: list[dict] = []
    aligned: list[AlignedPhoto | None] = []
    seen_stems: set[str] = set()
    for path in surface.files:
        rel = f"{surface.surface_id}/{path.name}"
        entry: dict = {"surface_id": surface.surface_id, "file": rel, "status": "ok", "reason": None}
        photo = image = markers = None
        try:
            if path.stem in seen_stems:
                raise AlignError(f"{rel}: another photo of this folder has the same stem {path.stem!r}")
            image = read_image(path)
            photo = align_photo(image, frame, quad_R, conf, name=rel)
            markers = photo.markers
            seen_stems.add(path.stem)
        except ImageError as error:
            entry.update(status="error", reason=str(error))
        except AlignError as error:
            entry.update(status="failed", reason=str(error))
            markers = error.markers
        if report_root is not None:
            _report_photo(entry, report_root / surface.surface_id, image, frame, quad_R, markers, photo)
        entries.append(entry)
        aligned.append(photo)
        progress(1)
    flags = [p.mirrored for p in aligned if p is not None]
    expected = False if strict_chirality or not flags else sum(flags) > len(flags) / 2
    for i, (entry, photo) in enumerate(zip(entries, aligned)):
        if photo is None:
            continue
        if photo.mirrored != expected:
            entry.update(status="failed", reason=(
                f"{entry['file']}: markers 0..3 go round the other way than "
                f"{'in the frame' if strict_chirality else 'in the other photos of the surface'} "
                f"(a misread marker id?)"))
            if "checks" in entry:
                entry["checks"]["problems"].append(problem("layout", "markers 0..3 go round the other way"))
            aligned[i] = None
            continue
        crop = Path("CropDataset") / surface.surface_id / f"{Path(entry['file']).stem}.jpg"
        entry.update(
            crop=crop.as_posix(), mask=mask_path(crop).as_posix(),
            H_R_to_photo=photo.H_R_to_photo.tolist(), H_R_to_crop=photo.H_R_to_crop.tolist(),
            crop_box=list(photo.crop_box), crop_size=[photo.crop.shape[1], photo.crop.shape[0]],
            crop_px_per_cm=round(photo.crop_px_per_cm, 3),
            reprojection_px=None if photo.reprojection_px is None else round(photo.reprojection_px, 3),
            marker_corners={str(k): np.round(q, 2).tolist() for k, q in sorted(photo.markers.corners.items())},
            markers_found_by={str(k): n for k, n in sorted(photo.markers.found_by.items())},
        )
    return entries, aligned


def _report_photo(entry: dict, folder: Path, image: np.ndarray | None, frame: ReferenceFrame, quad_R: np.ndarray,
                  markers: MarkerResult | None, photo: AlignedPhoto | None) -> None:
    """The contact sheet's part of one photo: its checks (with what to retake) and thumbnails."""
    if image is None:
        entry["checks"] = inspect_photo(np.zeros((1, 1), np.uint8), frame, None, None, False)
        return
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    entry["checks"] = inspect_photo(grey, frame, markers, None if photo is None else photo.crop_px_per_cm,
                                    photo is not None)
    entry["thumbnails"] = write_thumbnails(folder, Path(entry["file"]).stem, image, frame, markers, quad_R,
                                           None if photo is None else photo.crop)


def _copy_distractors(files: list[Path], inputs: Path, target: Path, manifest: dict,
                      failures: list[str]) -> list[dict]:
    """Copy distractor photos through (they are already cropped) with full bark masks."""
    entries = []
    if files:
        target.mkdir(parents=True, exist_ok=True)
    families = {str(inputs / d["file"]): d.get("family") for d in manifest.get("distractors", [])}
    for path in files:
        rel = f"{DISTRACTOR_DIR}/{path.name}"
        entry = {"file": rel, "family": families.get(str(path)), "status": "ok", "reason": None}
        try:
            image = read_image(path)
        except ImageError as error:
            entry.update(status="error", reason=str(error))
            log.warning("%s", error)
            failures.append(str(error))
        else:
            shutil.copyfile(path, target / path.name)
            write_png(mask_path(target / path.name), np.full(image.shape[:2], 255, np.uint8))
            entry["crop"] = f"CropDataset/{rel}"
        entries.append(entry)
    return entries


def summary_line(out: Path) -> str:
    """One line for the command's output, from OUT/alignment.json."""
    s = json.loads((Path(out) / "alignment.json").read_text())["summary"]
    return (f"aligned {s['photos_ok']}/{s['photos']} photos ({s['photos_failed']} failed), "
            f"{s['surfaces_with_points']}/{s['surfaces']} surfaces with points "
            f"(min {s['points_min']}, median {s['points_median']:.0f}, max {s['points_max']} per surface), "
            f"{s['distractors']} distractors, {s['seconds']:.1f} s "
            f"({s['seconds_per_surface']:.1f} s, {s['cpu_seconds_per_surface']:.1f} CPU s per surface)")


def _split_arg(text: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three fractions like 0.6,0.15,0.25, got {text!r}") from None
    if len(parts) != 3 or min(parts) < 0 or abs(sum(parts) - 1.0) > 1e-6:
        raise argparse.ArgumentTypeError(f"expected three fractions >= 0 that sum to 1, got {text!r}")
    return parts  # type: ignore[return-value]


def _positive(text: str, low: float, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be a number, got {text!r}") from None
    if not (np.isfinite(value) and value >= low):
        raise argparse.ArgumentTypeError(f"{what} must be >= {low:g}, got {text!r}")
    return value


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="barkid align",
        description="Crop frame photos to bark (CropDataset) and cut Bark-Aligned patch tuples.",
    )
    parser.add_argument("inputs", metavar="IN", type=Path,
                        help="IN/<surface_id>/*.jpg (Bark-Id layout) or a `barkid synth` folder")
    parser.add_argument("out", metavar="OUT", type=Path, help="output folder")
    parser.add_argument("--frame", metavar="FRAME", default=None,
                        help="the frame in the photos: a frame-<name>.json of `barkid frame`, or a name "
                        "(thesis, page); default IN/frame.json, else the thesis frame")
    parser.add_argument("--downsize", metavar="PHI", type=lambda t: _positive(t, 1.0, "--downsize"),
                        default=1.0, help="divide each crop by PHI >= 1 (default 1)")
    parser.add_argument("--margin", metavar="CM", type=lambda t: _positive(t, 0.0, "--margin"),
                        default=None, help="inset of the crop from the marker centres, cm "
                        "(default: just inside the frame's bark window)")
    parser.add_argument("--px-per-cm", metavar="K", type=lambda t: _positive(t, 1e-3, "--px-per-cm"),
                        default=None, help="resolution of the reference frame R (default: the "
                        f"manifest's, else {DEFAULT_PHOTO_PX_PER_CM:g}/PHI)")
    parser.add_argument("--marker-centre", choices=MARKER_CENTRES, default="diagonals",
                        help="intersection of the marker's diagonals (default, exact under "
                        "perspective) or the mean of its corners (the thesis)")
    parser.add_argument("--patch-mode", choices=PATCH_MODES, default="oriented",
                        help="oriented: pose-normalised by the detector (default); thesis: fixed 64 px")
    parser.add_argument("--orientation", choices=ORIENTATIONS, default="keypoint",
                        help="oriented patches: SIFT's angle (default) or the structure-tensor axis")
    parser.add_argument("--detect-sigma", metavar="SIGMA", type=lambda t: _positive(t, 0.0, "--detect-sigma"),
                        default=3.0, help="Gaussian blur before SIFT detection, crop pixels "
                        "(default 3 = the learned descriptors' query-time σ; 0 = none)")
    parser.add_argument("--detect-contrast", metavar="T", type=float, default=AlignConf.detect_contrast,
                        help="SIFT's DoG contrast threshold of those detections (default "
                        f"{AlignConf.detect_contrast:g}, OpenCV's, as the shipped models were trained; the "
                        "service detects at 0.02, and a fine-tune on points found at 0.02 did not retrieve better)")
    parser.add_argument("--detect-normalise", metavar="SPEC", default=AlignConf.detect_normalise,
                        help="illumination normalisation of the crop before that detection, as the "
                        f"signature presets' (default {AlignConf.detect_normalise}, as the shipped DeepBark was "
                        "trained; none: as the shipped SqueezeBark was)")
    parser.add_argument("--min-distance", metavar="PX", type=lambda t: _positive(t, 1.0, "--min-distance"),
                        default=AlignConf.min_distance, help="minimum spacing of the points in R, "
                        f"pixels (default {AlignConf.min_distance:g})")
    parser.add_argument("--seed", type=int, default=0, help="seed of the split (default 0)")
    parser.add_argument("--split", type=_split_arg, default=(0.6, 0.15, 0.25),
                        help="train,validation,test fractions by tree (default 0.6,0.15,0.25)")
    parser.add_argument("--workers", type=int, default=1,
                        help="surfaces aligned in parallel processes (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        conf = AlignConf(frame=args.frame, downsize=args.downsize, margin_cm=args.margin, px_per_cm=args.px_per_cm,
                         marker_centre=args.marker_centre, patch_mode=args.patch_mode,
                         orientation=args.orientation, detect_sigma=args.detect_sigma,
                         detect_contrast=args.detect_contrast, detect_normalise=args.detect_normalise, seed=args.seed,
                         min_distance=args.min_distance, split=args.split, workers=args.workers,
                         progress=not args.quiet)
        out = main(conf, args.inputs, args.out)
    except ValueError as error:
        print(f"barkid align: {error}", file=sys.stderr)
        return 2
    print(summary_line(out))
    print(f"contact sheet: {out / 'contact_sheet.html'}")
    failures = json.loads((out / "alignment.json").read_text())["summary"]["failures"]
    for reason in failures:
        print(f"  not aligned: {reason}")
    return 0 if json.loads((out / "alignment.json").read_text())["summary"]["surfaces_with_points"] else 1
