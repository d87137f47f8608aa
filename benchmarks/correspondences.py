"""Detector against descriptor: how many keypoints two photos of one surface share, and how many
of those each descriptor matches correctly.

For every pair of photos of a surface of a `barkid align` output, the true correspondence comes
from the two photos' homographies (alignment.json H_R_to_crop): a keypoint of photo a is
*repeatable* when photo b has a keypoint within 3 px of its true position, and a mutual
nearest-neighbour match is *correct* when it lands within 3 px. correct / repeatable is what a
descriptor does with what the detector gave it; repeatable / keypoints is the detector's share.
GV counts the matches geometric verification keeps (and how many of those are correct).

The pairs are grouped by light condition, read from the `barkid synth` manifest of the photos
(alignment.json's input folder, or `--manifest`): "standard, same light" (two poses under one
lamp placement), "standard" (the lamp moved), "harsh", "random", and "a × b" for two photos of
different conditions. Per group: the keypoints' repeatability (repeatable / the fewer keypoints
of the two photos) and, per descriptor, how often a repeatable point is still matched to itself
(correct / repeatable) — how hard each light is for SIFT, and what a learned descriptor gets
back. Photos without a manifest entry are of condition "unknown".

`--normalise SPEC` detects on the illumination-normalised image (`SignatureConf.normalise`, e.g.
clahe:2:8, divide:32); the descriptors read the original image, or with `--describe-normalised`
SIFT / RootSIFT read the blurred normalised image too (the learned descriptors always read the
original). `--max-keypoints` replaces γ.

`--sift-on-patches` also describes the learned descriptors' 64×64 patches with SIFT (a keypoint
at the patch centre spanning the patch): SIFT on our patches against OpenCV's own SIFT shows
what the patch framing costs, apart from any network (it is how the sense of SIFT's keypoint angle
was settled: docs/eval/patch_orientation.md).

    python benchmarks/correspondences.py DATA [--split test] [--surfaces 4]
        [--descriptor sift,deepbark] [--weights-dir DIR] [--sigma 3] [--contrast-threshold T]
        [--normalise SPEC] [--describe-normalised] [--max-keypoints N] [--sift-on-patches] [--manifest SYNTH/manifest.json] [--json FILE]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from indexer import MAX_IMAGE_PIXELS  # noqa: E402,F401  (decode limit before cv2)

# isort: split

import cv2  # noqa: E402
from tqdm import tqdm  # noqa: E402

from indexer.core.imageio import read_image, read_mask  # noqa: E402
from indexer.core.matching import geometric_verification, match_table, putative_matches  # noqa: E402
from indexer.core.patches import PatchConf, extract_patches  # noqa: E402
from indexer.core.signatures import detect_keypoints, make_backend, prepare, preset  # noqa: E402

RADIUS_PX = 3.0


def _sift_of_patches(patches: np.ndarray) -> np.ndarray:
    """(N, 64, 64) u8 -> (N, 128) unit SIFT descriptors of a keypoint spanning each patch."""
    sift, out = cv2.SIFT_create(), np.zeros((len(patches), 128), np.float32)
    centre = [cv2.KeyPoint(31.5, 31.5, 64.0 / 6.0, 0.0)]  # SIFT's window = 6 × size
    for i, patch in enumerate(patches):
        _, d = sift.compute(patch, centre)
        out[i] = d[0] / (np.linalg.norm(d[0]) + 1e-12)
    return out


def describe_photo(crop: np.ndarray, mask: np.ndarray, descriptors: list[str], backends: dict, sigma: float | None,
                   sift_on_patches: bool, contrast_threshold: float | None = None, normalise: str | None = None,
                   max_keypoints: int | None = None,
                   describe_normalised: bool = False) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """One photo's keypoints (N, 4) — SIFT's detector, the first descriptor's preset — and each
    variant's descriptors (N, 128). describe_normalised: SIFT reads the detection image."""
    conf = preset(descriptors[0], sigma=sigma, contrast_threshold=contrast_threshold, normalise=normalise,
                  max_keypoints=max_keypoints)
    prepared = prepare(crop, mask, conf)
    keypoints = detect_keypoints(prepared, conf)
    out = {}
    for name in descriptors:
        backend = backends[name]
        blurred = prepared.detector_input if describe_normalised else prepared.blurred
        out[name] = backend.describe(blurred if backend.reads_blurred else prepared.small, keypoints)
    if sift_on_patches:
        for orientation in ("keypoint", "structure"):
            patches = extract_patches(prepared.small, keypoints, PatchConf(orientation=orientation))
            out[f"sift-on-patches ({orientation})"] = _sift_of_patches(patches)
    return keypoints, out


def photo_lights(alignment: dict, manifest_path: Path | None) -> dict[str, dict]:
    """Light of each photo by its file (``<surface>/<name>.jpg``): {"condition", "lamps"} from the
    synth manifest, {} when there is none."""
    path = manifest_path or Path(alignment.get("input", "")) / "manifest.json"
    if not path.is_file():
        return {}
    manifest = json.loads(path.read_text())
    default = manifest.get("light", "standard")
    return {image["file"]: {"condition": image.get("light_condition", default),
                            "lamps": json.dumps(image.get("lamps") or [image.get("light")])}
            for surface in manifest.get("surfaces", []) for image in surface["images"]}


def pair_group(light_a: dict | None, light_b: dict | None) -> str:
    """The light group of a photo pair: "<condition>, same light" (same lamps), "<condition>", or
    "<a> × <b>" for two conditions (sorted)."""
    a, b = (light or {"condition": "unknown", "lamps": None} for light in (light_a, light_b))
    if a["condition"] != b["condition"]:
        return " × ".join(sorted((a["condition"], b["condition"])))
    if a["lamps"] is not None and a["lamps"] == b["lamps"]:
        return f"{a['condition']}, same light"
    return a["condition"]


def print_tables(totals: dict[str, dict[str, np.ndarray]], keypoints_per_photo: float) -> dict:
    """One table per light group (descriptors as rows) and a summary across groups. -> figures."""
    figures: dict = {}
    for group in sorted(totals, key=lambda g: (g != "all", g)):
        rows = totals[group]
        first = next(iter(rows.values()))
        pairs, repeatable, fewer = first[5], first[0], first[6]
        repeatability = repeatable / max(fewer, 1)
        print(f"\n{group}: {int(pairs)} pairs, repeatability {repeatability:.3f} "
              f"({repeatable / pairs:.1f} repeatable keypoints a pair)")
        print(f"  {'descriptor':32s} mutual  correct  correct/repeatable  GV kept  GV correct")
        figures[group] = {"pairs": int(pairs), "repeatability": repeatability, "repeatable": repeatable / pairs,
                          "descriptors": {}}
        for name, (rep, mutual, correct, gv, gv_correct, n, _) in rows.items():
            figures[group]["descriptors"][name] = {
                "mutual": mutual / n, "correct": correct / n, "correct_of_repeatable": correct / max(rep, 1),
                "gv": gv / n, "gv_correct": gv_correct / n}
            print(f"  {name:32s} {mutual / n:6.1f} {correct / n:8.1f} {correct / max(rep, 1):19.3f} "
                  f"{gv / n:8.1f} {gv_correct / n:11.1f}")
    names = list(next(iter(totals.values())))
    print(f"\nper light group ({keypoints_per_photo:.0f} keypoints a photo): repeatability, then "
          "correct/repeatable per descriptor")
    print(f"  {'light group':32s} {'pairs':>6s} {'repeat.':>8s} " + " ".join(f"{n[:12]:>12s}" for n in names))
    for group, entry in figures.items():
        print(f"  {group:32s} {entry['pairs']:6d} {entry['repeatability']:8.3f} "
              + " ".join(f"{entry['descriptors'][n]['correct_of_repeatable']:12.3f}" for n in names))
    return figures


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("data", type=Path, help="a `barkid align` output")
    parser.add_argument("--split", default="test")
    parser.add_argument("--surfaces", type=int, default=4)
    parser.add_argument("--descriptor", default="sift,deepbark")
    parser.add_argument("--weights-dir", type=Path, default=None)
    parser.add_argument("--precision", default="int8", choices=("int8", "fp32"))
    parser.add_argument("--sigma", type=float, default=None, help="blur before detection (default: preset)")
    parser.add_argument("--contrast-threshold", type=float, default=None,
                        help="SIFT's DoG contrast threshold (default: preset)")
    parser.add_argument("--normalise", default=None,
                        help="illumination normalisation before detection, e.g. clahe:2:8, divide:32 (default: preset)")
    parser.add_argument("--describe-normalised", action="store_true",
                        help="SIFT / RootSIFT describe the normalised image too")
    parser.add_argument("--max-keypoints", type=int, default=None, help="γ (default: preset)")
    parser.add_argument("--sift-on-patches", action="store_true")
    parser.add_argument("--manifest", type=Path, default=None,
                        help="the photos' `barkid synth` manifest.json (default: alignment.json's input folder)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    manifest = json.loads((args.data / "alignment.json").read_text())
    lights = photo_lights(manifest, args.manifest)
    surfaces = json.loads((args.data / "splits.json").read_text())[args.split][:args.surfaces]
    photos: dict[str, list[dict]] = {}
    for photo in manifest["photos"]:
        if photo["status"] == "ok" and photo["surface_id"] in surfaces:
            photos.setdefault(photo["surface_id"], []).append(photo)
    descriptors = args.descriptor.split(",")
    backends = {name: make_backend(name, args.precision, args.weights_dir) for name in descriptors}
    # light group -> descriptor -> sums of (repeatable, mutual, correct, GV kept, GV correct, pairs,
    # the fewer keypoints of the two photos)
    totals: dict[str, dict[str, np.ndarray]] = {}
    keypoint_counts, started = [], time.perf_counter()
    for surface in tqdm(surfaces, desc="surfaces", unit="surface"):
        described = [describe_photo(read_image(args.data / p["crop"]), read_mask(args.data / p["mask"]), descriptors,
                                    backends, args.sigma, args.sift_on_patches, args.contrast_threshold,
                                    args.normalise, args.max_keypoints, args.describe_normalised)
                     for p in photos[surface]]
        homographies = [np.asarray(p["H_R_to_crop"], np.float64) for p in photos[surface]]
        keypoint_counts += [len(kp) for kp, _ in described]
        for a, b in itertools.combinations(range(len(described)), 2):
            (kp_a, desc_a), (kp_b, desc_b) = described[a], described[b]
            if not len(kp_a) or not len(kp_b):
                continue
            a_to_b = homographies[b] @ np.linalg.inv(homographies[a])
            true_xy = cv2.perspectiveTransform(kp_a[None, :, :2].astype(np.float64), a_to_b)[0]
            distance = np.linalg.norm(true_xy[:, None] - kp_b[None, :, :2], axis=2)
            repeatable = int((distance.min(axis=1) < RADIUS_PX).sum())
            groups = ("all", pair_group(lights.get(photos[surface][a]["file"]), lights.get(photos[surface][b]["file"])))
            for name in desc_a:
                table = match_table(desc_a[name], desc_b[name], second=False)
                mutual = putative_matches(desc_a[name], desc_b[name], table=table).pairs
                gv = geometric_verification(kp_a, desc_a[name], kp_b, desc_b[name], table=table).pairs
                row = np.array([repeatable, len(mutual), (distance[mutual[:, 0], mutual[:, 1]] < RADIUS_PX).sum(),
                                len(gv), (distance[gv[:, 0], gv[:, 1]] < RADIUS_PX).sum() if len(gv) else 0, 1,
                                min(len(kp_a), len(kp_b))], float)
                for group in groups:
                    totals.setdefault(group, {})[name] = totals.get(group, {}).get(name, 0) + row
    figures = {"data": str(args.data), "split": args.split, "surfaces": surfaces,
               "settings": {"sigma": args.sigma, "contrast_threshold": args.contrast_threshold,
                            "normalise": args.normalise, "max_keypoints": args.max_keypoints,
                            "describe_normalised": args.describe_normalised},
               "keypoints_per_photo": float(np.mean(keypoint_counts)), "seconds": round(time.perf_counter() - started, 1),
               "descriptors": {}}
    print(f"{len(surfaces)} surfaces, {figures['keypoints_per_photo']:.0f} keypoints a photo; per pair of photos:")
    print(f"{'descriptor':32s} repeatable  mutual  correct  correct/repeatable  GV kept  GV correct")
    for name, (rep, mutual, correct, gv, gv_correct, pairs, _) in totals.get("all", {}).items():
        figures["descriptors"][name] = {"repeatable": rep / pairs, "mutual": mutual / pairs, "correct": correct / pairs,
                                        "correct_of_repeatable": correct / max(rep, 1), "gv": gv / pairs,
                                        "gv_correct": gv_correct / pairs, "pairs": int(pairs)}
        print(f"{name:32s} {rep / pairs:10.1f} {mutual / pairs:7.1f} {correct / pairs:8.1f} "
              f"{correct / max(rep, 1):19.3f} {gv / pairs:8.1f} {gv_correct / pairs:11.1f}")
    if totals:
        figures["light_groups"] = print_tables(totals, figures["keypoints_per_photo"])
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
