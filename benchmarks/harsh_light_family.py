"""Why one bark family fails under harsh side light: SIFT at the service settings, per family ×
light × pose pair, on the test surfaces of `barkid align` outputs.

The service bars (docs/eval/service_accuracy.md) enroll each surface from its 4 front-lit photos and
identify its 8 side-lit ones. This measures, for the same split and the same signatures
(`preset("sift")`, the service's GV α = 10, ρ = 0.2 from `indexer.serving.defaults`):

- per photo: keypoints; the share of bark-window pixels that are near-black (grey ≤ DARK) or
  near-white (grey ≥ BRIGHT);
- per photo pair of one surface, by pose pair (front↔front, front↔side, left↔right): repeatable
  keypoints and repeatability, correct mutual matches, GV-accepted and GV-correct matches (the
  true positions from alignment.json's homographies, `correspondences.RADIUS_PX`); how much of the
  near-black area the two photos share (Jaccard, in the second photo's frame); the correlation of
  their σ-blurred grey images once aligned; the repeatability of the second photo's keypoints
  that lie on a shadow edge (≥ EDGE of their disk near-black) and of the others;
- the service_accuracy protocol: gallery = the front-lit photos of every test surface (both
  families), queries = the side-lit photos; per query the GV score of its own surface, of the
  best other surface and of the best surface of another tree (a surface's score = its best
  photo's); rank-1 = own surface strictly first.

A *choice* changes the detector: `none` (the presets), a normalisation spec (`clahe:2:8`,
`divide:16`, …: `SignatureConf.normalise`), `,contrast=T` (SIFT's threshold), `,sigma=S` (the
blur before detection), `,shadow=F` (drop the keypoints whose disk is more than F near-black or
near-white, then keep the γ strongest: a mask of shadows and highlights on the detector's output).

`texture` renders fresh surfaces with the renderer's relief and shading and splits what SIFT
matches across a lamp move into paint and relief (see `texture`). docs/eval/harsh_light_family.md
has the figures.

    python benchmarks/harsh_light_family.py measure standard=DATA_S harsh=DATA_H --choice none \
        [--choice clahe:2:8 ...] [--max-surfaces N] --cache $BARKID_DATA_ROOT/elm/cache --json OUT.json
    python benchmarks/harsh_light_family.py table OUT.json [OUT.json ...] [--compact]
    python benchmarks/harsh_light_family.py figure DATA SURFACE [SURFACE ...] --out PNG [--choice none] [--query left_0]
    python benchmarks/harsh_light_family.py rescore OUT.json [...] --cache DIR
    python benchmarks/harsh_light_family.py plot OUT.json [OUT.json ...] --out PNG
    python benchmarks/harsh_light_family.py texture [--surfaces 8] --json OUT.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from indexer import MAX_IMAGE_PIXELS  # noqa: E402,F401  (decode limit before cv2)

# isort: split

import cv2  # noqa: E402
from tqdm import tqdm  # noqa: E402

from benchmarks.correspondences import RADIUS_PX  # noqa: E402
from indexer.core import keypoints as detector  # noqa: E402
from indexer.core.imageio import read_image, read_mask  # noqa: E402
from indexer.core.matching import (  # noqa: E402
    batched_geometric_verification,
    geometric_verification,
    match_table,
    putative_matches,
    spatial_neighbours,
)
from indexer.core.signatures import (  # noqa: E402
    Signature,
    load_signature,
    make_backend,
    prepare,
    preset,
    save_signature,
    to_input_frame,
)
from indexer.serving.defaults import GV_ALPHA, GV_RHO  # noqa: E402

DARK, BRIGHT = 15, 245  # grey levels: near-black (shadow), near-white (saturated)
EDGE = 0.2  # a keypoint whose disk is at least this share near-black sits on a shadow edge
STEEP_DEG = 30.0
FAMILY_CODES = {"EL": "elm", "RP": "redpine"}


def parse_choice(spec: str) -> dict:
    """"clahe:2:8,contrast=0.012,shadow=0.3,sigma=5" -> {"normalise", "contrast_threshold", "shadow", "sigma"}."""
    name, *options = spec.split(",")
    choice = {"normalise": name, "contrast_threshold": None, "shadow": None, "sigma": None}
    for option in options:
        key, value = option.split("=")
        choice[{"contrast": "contrast_threshold", "shadow": "shadow", "sigma": "sigma"}[key]] = float(value)
    detector.parse_normalisation(choice["normalise"])
    return choice


def disk_shares(flags: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """Share of flagged pixels in each keypoint's disk (radius = its size / 2, at least 3 px).
    flags (h, w) bool, keypoints (N, 4) -> (N,) float. One integral image; squares stand for disks."""
    integral = cv2.integral(flags.astype(np.uint8)).astype(np.float64)
    h, w = flags.shape
    r = np.maximum(keypoints[:, 2] / 2.0, 3.0)
    x0 = np.clip(np.round(keypoints[:, 0] - r).astype(int), 0, w)
    x1 = np.clip(np.round(keypoints[:, 0] + r).astype(int) + 1, 0, w)
    y0 = np.clip(np.round(keypoints[:, 1] - r).astype(int), 0, h)
    y1 = np.clip(np.round(keypoints[:, 1] + r).astype(int) + 1, 0, h)
    area = np.maximum((x1 - x0) * (y1 - y0), 1)
    return (integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]) / area


def signature_of(image: np.ndarray, mask: np.ndarray, choice: dict, backend) -> Signature:
    """The SIFT signature of one crop at the service's preset under a detector choice. With
    `shadow`, the detector's keypoints whose disk is more than that share near-black / near-white
    are dropped before the γ cap."""
    conf = preset("sift", normalise=choice["normalise"], contrast_threshold=choice["contrast_threshold"],
                  sigma=choice["sigma"])
    prepared = prepare(image, mask, conf)
    found = detector.detect_keypoints(prepared, contrast_threshold=conf.contrast_threshold, border=conf.border,
                                      size_margin=conf.size_margin, max_keypoints=10 ** 6)
    kp = found.keypoints
    if choice["shadow"] is not None:
        extreme = (prepared.small <= DARK) | (prepared.small >= BRIGHT)
        kp = kp[disk_shares(extreme, kp) <= choice["shadow"]]
    kp = kp[:conf.max_keypoints]
    descriptors = backend.describe(prepared.blurred, kp)
    return Signature(to_input_frame(kp, prepared.scale), descriptors, None, backend.model_id)


def choice_slug(spec: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in spec)


class Photo:
    """One crop: its signature, grey image, bark mask and homography from R."""

    def __init__(self, data: Path, entry: dict, signature: Signature):
        self.name = Path(entry["file"]).stem
        self.surface = entry["surface_id"]
        self.pose = self.name.rsplit("_", 2)[-2]  # front / left / right
        self.grey = cv2.cvtColor(read_image(data / entry["crop"]), cv2.COLOR_BGR2GRAY)
        self.bark = read_mask(data / entry["mask"]) > 0
        if self.bark.ndim == 3:
            self.bark = self.bark[:, :, 0]
        self.H = np.asarray(entry["H_R_to_crop"], np.float64)
        self.signature = signature
        self.dark = (self.grey <= DARK) & self.bark
        self.bright = (self.grey >= BRIGHT) & self.bark


def load_photos(data: Path, choice_spec: str, cache: Path, max_surfaces: int | None) -> list[Photo]:
    """Every test photo of `data` with its signature (cached per choice under `cache`)."""
    alignment = json.loads((data / "alignment.json").read_text())
    surfaces = json.loads((data / "splits.json").read_text())["test"]
    if max_surfaces:
        per_family = {code: [s for s in surfaces if s.startswith(code)] for code in FAMILY_CODES}
        surfaces = [s for code in FAMILY_CODES for s in per_family[code][:max_surfaces]]
    chosen = set(surfaces)
    choice, backend = parse_choice(choice_spec), make_backend("sift")
    photos = []
    entries = [p for p in alignment["photos"] if p["status"] == "ok" and p["surface_id"] in chosen]
    folder = cache / data.name / choice_slug(choice_spec)
    for entry in tqdm(entries, desc=f"{data.name} {choice_spec}", unit="photo"):
        path = folder / f"{Path(entry['file']).stem}.npz"
        if path.is_file():
            signature = load_signature(path)
        else:
            signature = signature_of(read_image(data / entry["crop"]), read_mask(data / entry["mask"]), choice, backend)
            save_signature(path, signature)
        photos.append(Photo(data, entry, signature))
    return photos


def pose_pair(a: Photo, b: Photo) -> str | None:
    kinds = {a.pose, b.pose}
    if kinds == {"front"}:
        return "front-front"
    if "front" in kinds:
        return "front-side"
    if kinds == {"left", "right"}:
        return "left-right"
    return None


def pair_figures(a: Photo, b: Photo) -> dict:
    """Correspondence figures of photo a (front where there is one) against photo b."""
    kp_a, kp_b = a.signature.keypoints, b.signature.keypoints
    a_to_b = b.H @ np.linalg.inv(a.H)
    true_xy = cv2.perspectiveTransform(kp_a[None, :, :2].astype(np.float64), a_to_b)[0]
    distance = np.linalg.norm(true_xy[:, None] - kp_b[None, :, :2], axis=2)
    repeatable_b = distance.min(axis=0) < RADIUS_PX
    table = match_table(a.signature.descriptors, b.signature.descriptors, second=False)
    mutual = putative_matches(a.signature.descriptors, b.signature.descriptors, table=table).pairs
    gv = geometric_verification(kp_a, a.signature.descriptors, kp_b, b.signature.descriptors, GV_ALPHA, GV_RHO,
                                table=table).pairs
    h, w = b.grey.shape
    warped_bark = cv2.warpPerspective(a.bark.astype(np.uint8), a_to_b, (w, h), flags=cv2.INTER_NEAREST) > 0
    common = warped_bark & b.bark
    warped_dark = cv2.warpPerspective(a.dark.astype(np.uint8), a_to_b, (w, h), flags=cv2.INTER_NEAREST) > 0
    union = ((warped_dark | b.dark) & common).sum()
    blur_a = cv2.warpPerspective(cv2.GaussianBlur(a.grey, (0, 0), 3.0).astype(np.float32), a_to_b, (w, h))
    blur_b = cv2.GaussianBlur(b.grey, (0, 0), 3.0).astype(np.float32)
    inner = cv2.erode(common.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    on_edge = disk_shares(b.dark, kp_b) >= EDGE
    return {
        "keypoints_a": len(kp_a), "keypoints_b": len(kp_b),
        "repeatable": int((distance.min(axis=1) < RADIUS_PX).sum()),
        "fewer": min(len(kp_a), len(kp_b)),
        "mutual": len(mutual), "correct": int((distance[mutual[:, 0], mutual[:, 1]] < RADIUS_PX).sum()),
        "gv": len(gv), "gv_correct": int((distance[gv[:, 0], gv[:, 1]] < RADIUS_PX).sum()) if len(gv) else 0,
        "dark_jaccard": float(((warped_dark & b.dark) & common).sum() / max(union, 1)),
        "grey_correlation": float(np.corrcoef(blur_a[inner], blur_b[inner])[0, 1]),
        "edge_keypoints_b": int(on_edge.sum()), "edge_repeatable_b": int((repeatable_b & on_edge).sum()),
        "other_keypoints_b": int((~on_edge).sum()), "other_repeatable_b": int((repeatable_b & ~on_edge).sum()),
    }


def gallery_scores(photos: list[Photo]) -> list[dict]:
    """service_accuracy protocol: front-lit gallery, side-lit queries, service GV; per query the own
    surface's score, the best other surface's and the best surface's of another tree (a surface
    scores its best photo; the service names trees, and a tree's other surface is not wrong)."""
    gallery = [p for p in photos if p.pose == "front"]
    databases = [(p.signature.descriptors, spatial_neighbours(p.signature.keypoints, GV_ALPHA)) for p in gallery]
    owners = np.array([p.surface for p in gallery])
    trees = np.array([tree_of(p.surface) for p in gallery])
    out = []
    for query in tqdm([p for p in photos if p.pose != "front"], desc="GV", unit="query"):
        kp = query.signature.keypoints
        accepted = batched_geometric_verification(kp, query.signature.descriptors, spatial_neighbours(kp, GV_ALPHA),
                                                  databases, GV_ALPHA, GV_RHO)
        scores = np.array([len(p) for p in accepted])
        own = int(scores[owners == query.surface].max())
        other_mask = owners != query.surface
        other_tree = trees != tree_of(query.surface)
        out.append({"query": query.name, "surface": query.surface, "own": own,
                    "best_other": int(scores[other_mask].max()), "best_other_tree": int(scores[other_tree].max()),
                    "best_other_surface": str(owners[other_mask][scores[other_mask].argmax()])})
    return out


def tree_of(surface: str) -> str:
    return surface.rsplit("_frame", 1)[0]


def family_of(surface: str) -> str:
    return FAMILY_CODES[surface.split("-")[0]]


def measure(data: Path, choice: str, cache: Path, max_surfaces: int | None) -> dict:
    photos = load_photos(data, choice, cache, max_surfaces)
    per_photo = {}
    for p in photos:
        key = f"{family_of(p.surface)} {'front' if p.pose == 'front' else 'side'}"
        row = per_photo.setdefault(key, {"photos": 0, "keypoints": 0.0, "dark": 0.0, "bright": 0.0,
                                         "keypoint_dark_share": 0.0, "keypoints_on_edge": 0.0})
        bark = max(int(p.bark.sum()), 1)
        kp = p.signature.keypoints
        shares = disk_shares(p.dark, kp) if len(kp) else np.zeros(0)
        row["photos"] += 1
        row["keypoints"] += len(kp)
        row["dark"] += p.dark.sum() / bark
        row["bright"] += p.bright.sum() / bark
        row["keypoint_dark_share"] += float(shares.mean()) if len(kp) else 0.0
        row["keypoints_on_edge"] += float((shares >= EDGE).mean()) if len(kp) else 0.0
    for row in per_photo.values():
        for key in ("keypoints", "dark", "bright", "keypoint_dark_share", "keypoints_on_edge"):
            row[key] /= row["photos"]
    by_surface: dict[str, list[Photo]] = {}
    for p in photos:
        by_surface.setdefault(p.surface, []).append(p)
    pairs: dict[str, dict] = {}
    for surface, group in tqdm(by_surface.items(), desc="pairs", unit="surface"):
        group = sorted(group, key=lambda p: (p.pose != "front", p.name))
        for a, b in itertools.combinations(group, 2):
            kind = pose_pair(a, b)
            if kind is None:
                continue
            figures = pair_figures(a, b)
            row = pairs.setdefault(f"{family_of(surface)} {kind}", {"pairs": 0})
            row["pairs"] += 1
            for key, value in figures.items():
                row[key] = row.get(key, 0.0) + value
    scores = gallery_scores(photos)
    return {"data": str(data), "choice": choice, "surfaces": sorted(by_surface), "photos": per_photo,
            "pairs": pairs, "queries": scores}


def summarise(run: dict) -> dict:
    """Per family: pair figures as means a pair, GV score medians, rank-1 and separation."""
    out = {"photos": run["photos"], "pairs": {}, "scores": {}}
    for key, row in run["pairs"].items():
        n = row["pairs"]
        out["pairs"][key] = {
            "pairs": n, "repeatability": row["repeatable"] / max(row["fewer"], 1),
            **{k: row[k] / n for k in ("repeatable", "mutual", "correct", "gv", "gv_correct", "dark_jaccard",
                                       "grey_correlation")},
            "edge_share_b": row["edge_keypoints_b"] / max(row["edge_keypoints_b"] + row["other_keypoints_b"], 1),
            "edge_repeat_b": row["edge_repeatable_b"] / max(row["edge_keypoints_b"], 1),
            "other_repeat_b": row["other_repeatable_b"] / max(row["other_keypoints_b"], 1)}
    queries = run["queries"]
    ceiling = max(q["best_other"] for q in queries)  # no wrong surface of any query scores above it
    for family in FAMILY_CODES.values():
        mine = [q for q in queries if family_of(q["surface"]) == family]
        own = np.array([q["own"] for q in mine])
        other = np.array([q["best_other"] for q in mine])
        other_tree = np.array([q.get("best_other_tree", -1) for q in mine])
        out["scores"][family] = {"queries": len(mine), "own_median": float(np.median(own)),
                                 "other_median": float(np.median(other)), "rank1": float((own > other).mean()),
                                 "tree_rank1": float((own > other_tree).mean()),
                                 "above_all_wrong": float((own > ceiling).mean()), "wrong_ceiling": ceiling}
    return out


def machine() -> dict:
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), "unknown")
    return {"cpu": model, "cores": os.cpu_count(), "load_average": [round(v, 2) for v in os.getloadavg()]}


def compact_table(runs: list[dict]) -> None:
    """One row per choice and light: per family the front↔side pair's repeatability and GV-correct
    matches, the side-lit queries' rank-1 and share above every wrong score."""
    print("| choice | light | elm: repeatability / GV correct a pair | elm: rank-1 / above every wrong | "
          "redpine: repeatability / GV correct a pair | redpine: rank-1 / above every wrong |")
    print("|---|---|---|---|---|---|")
    for run in runs:
        for light, entry in run["lights"].items():
            cells = []
            for family in FAMILY_CODES.values():
                pair = entry["summary"]["pairs"][f"{family} front-side"]
                score = entry["summary"]["scores"][family]
                cells += [f"{pair['repeatability']:.3f} / {pair['gv_correct']:.1f}",
                          f"{score['rank1']:.3f} / {score['above_all_wrong']:.3f}"]
            print(f"| `{run['choice']}` | {light} | " + " | ".join(cells) + " |")


def texture_table(result: dict) -> None:
    """The markdown table of a `texture` output."""
    print("| relief | light | keypoints front / side | repeatable (repeatability) | correct | GV correct | "
          f"steeper than {STEEP_DEG:.0f}° |")
    print("|---|---|---|---|---|---|---|")
    for key, r in result["rows"].items():
        name, light = key.split(" | ")
        print(f"| {name} | {light} | {r['keypoints_front']:.0f} / {r['keypoints_side']:.0f} | {r['repeatable']:.1f} "
              f"({r['repeatability']:.3f}) | {r['correct']:.1f} | {r['gv_correct']:.1f} | {r['steep']:.2f} |")


def table(paths: list[Path], compact: bool = False) -> None:
    """Markdown tables of one or more JSON outputs of `measure` (or of one `texture` output)."""
    runs = [json.loads(p.read_text()) for p in paths]
    if "rows" in runs[0]:
        texture_table(runs[0])
        return
    if compact:
        compact_table(runs)
        return
    print("| choice | light | family | photos | keypoints | near-black | near-white | keypoints on a shadow edge |")
    print("|---|---|---|---|---|---|---|---|")
    for run in runs:
        for light, entry in run["lights"].items():
            for key, row in sorted(entry["summary"]["photos"].items()):
                print(f"| `{run['choice']}` | {light} | {key} | {row['photos']} | {row['keypoints']:.0f} | "
                      f"{row['dark']:.3f} | {row['bright']:.4f} | {row['keypoints_on_edge']:.3f} |")
    print("\n| choice | light | family, pose pair | pairs | repeatable (repeatability) | mutual | correct | GV | "
          "GV correct | shadow Jaccard | grey corr. | repeat. of b's edge / other keypoints |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for run in runs:
        for light, entry in run["lights"].items():
            for key in sorted(entry["summary"]["pairs"]):
                r = entry["summary"]["pairs"][key]
                print(f"| `{run['choice']}` | {light} | {key} | {r['pairs']} | {r['repeatable']:.1f} "
                      f"({r['repeatability']:.3f}) | {r['mutual']:.1f} | {r['correct']:.1f} | {r['gv']:.1f} | "
                      f"{r['gv_correct']:.1f} | {r['dark_jaccard']:.2f} | {r['grey_correlation']:.2f} | "
                      f"{r['edge_repeat_b']:.3f} / {r['other_repeat_b']:.3f} |")
    print("\n| choice | light | family | side-lit queries | own surface GV median | best other surface median | "
          "rank-1 surface / tree | above every wrong score (ceiling) |")
    print("|---|---|---|---|---|---|---|---|")
    for run in runs:
        for light, entry in run["lights"].items():
            for family, s in entry["summary"]["scores"].items():
                tree = f"{s['tree_rank1']:.3f}" if "tree_rank1" in s else "—"
                print(f"| `{run['choice']}` | {light} | {family} | {s['queries']} | {s['own_median']:.0f} | "
                      f"{s['other_median']:.0f} | {s['rank1']:.3f} / {tree} | "
                      f"{s['above_all_wrong']:.3f} ({s['wrong_ceiling']}) |")


DRAWING = {"repeatable": (0, 210, 0), "not repeatable": (235, 40, 40), "GV correct": (255, 230, 0),
           "GV wrong": (230, 0, 230)}  # RGB, palette entries 64.. of `figure`


def pair_picture(a: Photo, b: Photo) -> tuple[np.ndarray, np.ndarray]:
    """Photos a and b side by side, with their keypoints (a keypoint of the other photo lands within
    3 px of its true position, or none) and the GV-accepted matches (correct or wrong) drawn on an
    overlay, under a caption. -> grey (h, w) u8 and overlay (h, w) u8: 0 = none, else 1 + the
    index of the `DRAWING` colour."""
    kp_a, kp_b = a.signature.keypoints, b.signature.keypoints
    a_to_b = b.H @ np.linalg.inv(a.H)
    true_xy = cv2.perspectiveTransform(kp_a[None, :, :2].astype(np.float64), a_to_b)[0]
    distance = np.linalg.norm(true_xy[:, None] - kp_b[None, :, :2], axis=2)
    gv = geometric_verification(kp_a, a.signature.descriptors, kp_b, b.signature.descriptors, GV_ALPHA, GV_RHO).pairs
    offset = a.grey.shape[1] + 10
    grey = np.zeros((max(a.grey.shape[0], b.grey.shape[0]) + 28, offset + b.grey.shape[1]), np.uint8)
    grey[28:28 + a.grey.shape[0], :a.grey.shape[1]] = a.grey
    grey[28:28 + b.grey.shape[0], offset:] = b.grey
    overlay = np.zeros_like(grey)
    for kp, hit, dx in ((kp_a, distance.min(axis=1) < RADIUS_PX, 0), (kp_b, distance.min(axis=0) < RADIUS_PX, offset)):
        for (x, y, size, _), ok in zip(kp, hit):
            cv2.circle(overlay, (int(x) + dx, int(y) + 28), max(int(size / 2), 3), 1 if ok else 2, 1)
    for i, j in gv:
        cv2.line(overlay, (int(kp_a[i, 0]), int(kp_a[i, 1]) + 28), (int(kp_b[j, 0]) + offset, int(kp_b[j, 1]) + 28),
                 3 if distance[i, j] < RADIUS_PX else 4, 1)
    correct = int(sum(distance[i, j] < RADIUS_PX for i, j in gv))
    label = (f"{a.name} ({len(kp_a)} keypoints) | {b.name.split(a.surface + '_')[1]} ({len(kp_b)}): "
             f"{int((distance.min(axis=1) < RADIUS_PX).sum())} repeatable, GV {len(gv)} ({correct} correct)")
    cv2.putText(grey, label, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, 255, 1, cv2.LINE_AA)
    print(label)
    return grey, overlay


def figure(data: Path, surfaces: list[str], choice: str, query: str, cache: Path, out: Path) -> None:
    """One row per surface: its front_0 photo against its `query` photo (`pair_picture`), saved as a
    palette PNG (64 greys and the 4 drawing colours) to keep it small, with a legend row."""
    from PIL import Image

    photos = {p.name: p for p in load_photos(data, choice, cache, None) if p.surface in set(surfaces)}
    rows = [pair_picture(photos[f"{s}_front_0"], photos[f"{s}_{query}"]) for s in surfaces]
    width = max(g.shape[1] for g, _ in rows)
    legend_grey = np.zeros((26, width), np.uint8)
    legend_overlay = np.zeros_like(legend_grey)
    for n, name in enumerate(DRAWING):
        cv2.rectangle(legend_overlay, (10 + 220 * n, 6), (30 + 220 * n, 20), n + 1, -1)
        cv2.putText(legend_grey, name, (38 + 220 * n, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 255, 1, cv2.LINE_AA)
    pad = [(np.pad(g, ((0, 6), (0, width - g.shape[1]))), np.pad(o, ((0, 6), (0, width - o.shape[1])))) for g, o in rows]
    grey = np.vstack([legend_grey] + [g for g, _ in pad])
    overlay = np.vstack([legend_overlay] + [o for _, o in pad])
    index = np.where(overlay > 0, 63 + overlay, grey >> 2).astype(np.uint8)
    palette = [v for level in range(64) for v in (level * 255 // 63,) * 3]
    palette += [v for colour in DRAWING.values() for v in colour]
    picture = Image.fromarray(index, mode="P")
    picture.putpalette(palette)
    out.parent.mkdir(parents=True, exist_ok=True)
    picture.save(out, optimize=True)


def texture(surfaces: int, seed: int, px_per_cm: float) -> dict:
    """What of each family's relief and paint survives the lamp move, rendered afresh with the
    renderer's own relief and shading (`indexer.synth`): per surface, its bark window (no frame,
    no trunk curvature, no camera pose, blur or noise: the photos share one pixel grid, so a true
    correspondence is the same pixel) lit by the three tripod lamps of a light (`sample_lamps`),
    exposed as `auto_exposure` does for the median bark, square-root gamma, downsized to the crops'
    px_per_cm; the share of the window sloped more than STEEP_DEG, pixel by pixel of R (walls and
    rough facets, whose shading turns with the lamp); the service's SIFT signature of each; for the front photo against each side photo:
    repeatability, correct mutual matches and GV-correct matches (service GV). Variants: the
    family as rendered; its albedo made flat (shading only: texture from relief); its relief made
    flat (albedo only); elm with its cork roughness and cross-cracks off; and, for the families as
    rendered, the harsh side lamps against the standard set-up's front lamp (raised 25–40° along
    the trunk instead of harsh's 10–25°, which lights the front photo more frontally)."""
    from indexer.core.signatures import compute_signature
    from indexer.synth.lights import sample_lamps
    from indexer.synth.relief import make_relief, sample_params
    from indexer.synth.scene import R_PX_PER_CM, Layout, shade

    layout = Layout(R_PX_PER_CM)
    rows, cols = layout.window_slices()
    shape = (rows.stop - rows.start, cols.stop - cols.start)
    factor = px_per_cm / R_PX_PER_CM
    size = (int(round(shape[1] * factor)), int(round(shape[0] * factor)))
    backend, conf = make_backend("sift"), preset("sift")
    variants = {"elm": ("elm", {}, None), "elm, shading only": ("elm", {}, "albedo"),
                "elm, albedo only": ("elm", {}, "height"),
                "elm, no cork or cross-cracks": ("elm", {"cork": 0.0, "cross_cracks": 0.0}, None),
                "redpine": ("redpine", {}, None), "redpine, shading only": ("redpine", {}, "albedo"),
                "redpine, albedo only": ("redpine", {}, "height")}

    def photo(relief, lamp) -> Signature:
        radiance = shade(relief.height, relief.albedo, relief.gloss, R_PX_PER_CM, lamp)[:, :, 1]
        exposure = 0.14 / max(float(np.median(radiance)), 1e-4)
        grey = np.clip(np.sqrt(np.maximum(radiance * exposure, 0.0)) * 255.0, 0, 255)
        small = cv2.resize(grey.astype(np.float32), size, interpolation=cv2.INTER_AREA)
        return compute_signature(np.round(small).astype(np.uint8), None, backend, conf)

    out: dict = {}
    for name, (family, overrides, flat) in variants.items():
        lights = ("standard", "harsh") + (("harsh, standard front",) if not overrides and flat is None else ())
        for light in lights:
            row = out.setdefault(f"{name} | {light}", {"pairs": 0, "keypoints_front": 0.0, "keypoints_side": 0.0,
                                                       "repeatable": 0.0, "fewer": 0.0, "correct": 0.0,
                                                       "gv_correct": 0.0, "steep": 0.0})
            for index in range(surfaces):
                rng = np.random.default_rng([seed, index, 0 if family == "elm" else 1])
                relief = make_relief(family, {**sample_params(family, rng), **overrides}, shape, R_PX_PER_CM, rng)
                if flat == "albedo":
                    relief.albedo = np.full_like(relief.albedo, float(np.median(relief.albedo)))
                elif flat == "height":
                    relief.height = np.zeros_like(relief.height)
                slope = np.hypot(*np.gradient(relief.height.astype(np.float64)))  # R px of height a px
                row["steep"] += float((slope > np.tan(np.radians(STEEP_DEG))).mean()) / surfaces
                scene = {"lamp_distance_cm": 90.0, "lamp_colour": [1.0, 1.0, 1.0]}
                lamps = sample_lamps(np.random.default_rng([seed, index, 2]), scene, light.split(",")[0])
                if light == "harsh, standard front":  # the harsh side lamps, the standard set-up's front lamp
                    lamps[0] = sample_lamps(np.random.default_rng([seed, index, 2]), scene, "standard")[0]
                shots = {lamp.name: photo(relief, lamp) for lamp in lamps}
                a = shots["front"]
                for side in ("left", "right"):
                    b = shots[side]
                    distance = np.linalg.norm(a.keypoints[:, None, :2] - b.keypoints[None, :, :2], axis=2)
                    table = match_table(a.descriptors, b.descriptors, second=False)
                    mutual = putative_matches(a.descriptors, b.descriptors, table=table).pairs
                    gv = geometric_verification(a.keypoints, a.descriptors, b.keypoints, b.descriptors, GV_ALPHA,
                                                GV_RHO, table=table).pairs
                    row["pairs"] += 1
                    row["keypoints_front"] += len(a)
                    row["keypoints_side"] += len(b)
                    row["repeatable"] += int((distance.min(axis=1) < RADIUS_PX).sum())
                    row["fewer"] += min(len(a), len(b))
                    row["correct"] += int((distance[mutual[:, 0], mutual[:, 1]] < RADIUS_PX).sum())
                    row["gv_correct"] += int((distance[gv[:, 0], gv[:, 1]] < RADIUS_PX).sum()) if len(gv) else 0
            n = row["pairs"]
            row["repeatability"] = row["repeatable"] / max(row["fewer"], 1)
            for key in ("keypoints_front", "keypoints_side", "repeatable", "correct", "gv_correct"):
                row[key] /= n
            print(f"{name:30s} {light:22s} keypoints {row['keypoints_front']:.0f} / {row['keypoints_side']:.0f}  "
                  f"repeatable {row['repeatable']:.1f} ({row['repeatability']:.3f})  correct {row['correct']:.1f}  "
                  f"GV correct {row['gv_correct']:.1f}  steep {row['steep']:.2f}", flush=True)
    return out


def plot(paths: list[Path], out: Path) -> None:
    """Left: each side-lit query's GV score against its own surface and against the best surface
    of another tree (the first output, both lights). Right: GV-correct matches a front↔side pair
    per choice, family and light."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [json.loads(p.read_text()) for p in paths]
    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [1, 1.4]})
    styles = {("elm", "harsh"): ("tab:red", "o"), ("redpine", "harsh"): ("tab:blue", "o"),
              ("elm", "standard"): ("tab:red", "x"), ("redpine", "standard"): ("tab:blue", "x")}
    top = 1
    for light, entry in runs[0]["lights"].items():
        for family in FAMILY_CODES.values():
            mine = [q for q in entry["queries"] if family_of(q["surface"]) == family]
            own = np.array([q["own"] for q in mine])
            other = np.array([q["best_other_tree"] for q in mine])
            colour, marker = styles[(family, light)]
            left.scatter(other, own, s=12, c=colour, marker=marker, alpha=0.6,
                         label=f"{family}, {light}: rank-1 {(own > other).mean():.2f}")
            top = max(top, own.max(), other.max())
    left.plot([0, top], [0, top], color="grey", lw=0.8)
    left.set_xscale("symlog", linthresh=10)
    left.set_yscale("symlog", linthresh=10)
    left.set_xlabel("best surface of another tree (GV score)")
    left.set_ylabel("own surface (GV score)")
    left.set_title(f"front-lit gallery, side-lit queries, `{runs[0]['choice']}`")
    left.legend(fontsize=8)
    labels, width = [], 0.8 / max(len(runs), 1)
    groups = [(light, family) for light in ("standard", "harsh") for family in FAMILY_CODES.values()]
    for i, run in enumerate(runs):
        values = [run["lights"][light]["summary"]["pairs"][f"{family} front-side"]["gv_correct"]
                  if light in run["lights"] else 0.0 for light, family in groups]
        right.bar(np.arange(len(groups)) + i * width, values, width, label=f"`{run['choice']}`")
    labels = [f"{family}\n{light}" for light, family in groups]
    right.set_xticks(np.arange(len(groups)) + width * (len(runs) - 1) / 2, labels)
    right.set_ylabel("GV-correct matches a front↔side pair")
    right.set_title("detector choices (SIFT, service GV)")
    right.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    m = sub.add_parser("measure")
    m.add_argument("data", nargs="+", help="LIGHT=DATA: a `barkid align` output per light")
    m.add_argument("--choice", action="append", default=None)
    m.add_argument("--max-surfaces", type=int, default=None, help="test surfaces per family (default: all)")
    m.add_argument("--cache", type=Path, required=True)
    m.add_argument("--json", type=Path, required=True, help="one file per choice: the name gets -<choice>")
    t = sub.add_parser("table")
    t.add_argument("json", nargs="+", type=Path)
    t.add_argument("--compact", action="store_true", help="one row per choice and light")
    f = sub.add_parser("figure")
    f.add_argument("data", type=Path)
    f.add_argument("surface", nargs="+")
    f.add_argument("--choice", default="none")
    f.add_argument("--query", default="left_0")
    f.add_argument("--cache", type=Path, required=True)
    f.add_argument("--out", type=Path, required=True)
    r = sub.add_parser("rescore", help="redo the gallery scores of a measure output from its cached signatures")
    r.add_argument("json", nargs="+", type=Path)
    r.add_argument("--cache", type=Path, required=True)
    g = sub.add_parser("plot")
    g.add_argument("json", nargs="+", type=Path, help="measure outputs; the first gives the scatter")
    g.add_argument("--out", type=Path, required=True)
    x = sub.add_parser("texture")
    x.add_argument("--surfaces", type=int, default=6, help="fresh surfaces per family")
    x.add_argument("--seed", type=int, default=9191)
    x.add_argument("--px-per-cm", type=float, default=13.6, help="the crops' median resolution")
    x.add_argument("--json", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.command == "texture":
        result = {"command": " ".join(sys.argv), "machine": machine(),
                  "rows": texture(args.surfaces, args.seed, args.px_per_cm)}
        args.json.write_text(json.dumps(result, indent=1))
        return 0
    if args.command == "rescore":
        for path in args.json:
            result = json.loads(path.read_text())
            for entry in result["lights"].values():
                surfaces = entry["surfaces"]
                per_family = max(sum(s.startswith(code) for s in surfaces) for code in FAMILY_CODES)
                photos = load_photos(Path(entry["data"]), result["choice"], args.cache, per_family)
                entry["queries"] = gallery_scores([p for p in photos if p.surface in set(surfaces)])
                entry["summary"] = summarise(entry)
            path.write_text(json.dumps(result, indent=1))
        return 0
    if args.command == "plot":
        plot(args.json, args.out)
        return 0
    if args.command == "table":
        table(args.json, args.compact)
        return 0
    if args.command == "figure":
        figure(args.data, args.surface, args.choice, args.query, args.cache, args.out)
        return 0
    for choice in args.choice or ["none"]:
        started, lights = time.perf_counter(), {}
        before = machine()
        for item in args.data:
            light, path = item.split("=", 1)
            run = measure(Path(path), choice, args.cache, args.max_surfaces)
            lights[light] = {**run, "summary": summarise(run)}
        result = {"choice": choice, "command": " ".join(sys.argv), "machine_start": before,
                  "machine_end": machine(), "seconds": round(time.perf_counter() - started, 1),
                  "gv": {"alpha": GV_ALPHA, "rho": GV_RHO}, "dark": DARK, "bright": BRIGHT, "edge": EDGE,
                  "lights": lights}
        out = args.json.with_name(f"{args.json.stem}-{choice_slug(choice)}{args.json.suffix}")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1))
        print(f"wrote {out} ({result['seconds']} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
