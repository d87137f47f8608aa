"""Does a shading-invariant image keep the matches that grazing light takes from SIFT? A probe.

    .venv/bin/python benchmarks/chromaticity_matches.py --gallery G [--role validation] [--out FILE]

G is a registry gallery (`indexer.pipeline.registry_gallery`). For every surface of the role (by
default ``validation``: never the held-out ``test`` role), each side-lit query photo is matched
against its own surface's first enrolled (front-lit) photo and against the next surface's, in
two images of the same photo:

- ``grey``: the photo as the service describes it (`compute_signature`, the SIFT preset: CLAHE
  keypoints, 500 strongest);
- ``chroma``: its red chromaticity R / (R + G + B), stretched to 0–255 between its 1st and 99th
  percentiles (`indexer.core.channels.photo_channel`), described by the same code as a grey photo
  (the ``sift-chroma`` descriptor, SIFT's preset on that channel). Under light of one colour, shading
  and cast shadows scale R, G and B alike, so the ratio keeps the bark's colour (moss, lichen,
  plates) where intensity keeps the shadows.

A pair's score is the number of Lowe-ratio (0.8) matches one similarity transform explains
(OpenCV RANSAC at 0.027 of the photo's keypoint extent, the service's tolerance): a probe of the
signal, not the service's GV. A query counts as found when its own score exceeds every impostor
score of that image kind in the run (a false accept rate of 0 on this sample). One line per
(image kind, family, light): `chromaticity kind=K family=F light=L queries=N own_median=..
impostor_median=.. found=..`, and a line per kind for all; ``--out`` writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

import registry  # noqa: E402  (the registry benchmark's machine line)

from indexer.core.matching.similarity import keypoint_extent  # noqa: E402
from indexer.core.signatures import compute_signature, make_backend, preset  # noqa: E402
from indexer.pipeline.registry_gallery import load_plan, photo_path, surface_entry  # noqa: E402
from indexer.pipeline.selection import portable_text  # noqa: E402

KINDS = ("grey", "chroma")
DESCRIPTORS = {"grey": "sift", "chroma": "sift-chroma"}  # the descriptor of each image kind
TOLERANCE = 0.027  # of the keypoint extent, as the service's similarity check


def signature_of(path: Path, kind: str):
    """The photo's signature as the service's SIFT (grey) or sift-chroma (red chromaticity) makes it."""
    descriptor = DESCRIPTORS[kind]
    return compute_signature(cv2.imread(str(path), cv2.IMREAD_COLOR), None, make_backend(descriptor), preset(descriptor))


def explained_matches(query, enrolled) -> int:
    """Lowe-ratio matches of query -> enrolled that one similarity transform explains."""
    if len(query.descriptors) < 2 or len(enrolled.descriptors) < 2:
        return 0
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(query.descriptors, enrolled.descriptors, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.8 * p[1].distance]
    if len(good) < 3:
        return 0
    a = np.float32([query.keypoints[m.queryIdx, :2] for m in good])
    b = np.float32([enrolled.keypoints[m.trainIdx, :2] for m in good])
    tolerance = TOLERANCE * keypoint_extent(enrolled.keypoints)
    _, inliers = cv2.estimateAffinePartial2D(a, b, ransacReprojThreshold=float(tolerance), maxIters=2000,
                                             confidence=0.999)
    return 0 if inliers is None else int(inliers.sum())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--gallery", type=Path, required=True)
    parser.add_argument("--role", default="validation", choices=("validation", "filler"))
    parser.add_argument("--surfaces", type=int, default=None, help="the first N surfaces of the role")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    cv2.setRNGSeed(0)
    indices = list(load_plan(args.gallery).role_ranges()[args.role])[:args.surfaces]
    entries = {i: surface_entry(args.gallery, i) for i in indices}
    rows: dict[tuple, list] = defaultdict(list)  # (kind, family, light) -> [(own, impostor)]
    for position, index in enumerate(tqdm(indices, desc="surfaces", unit="surface")):
        other = indices[(position + 1) % len(indices)]
        queries = entries[index]["queries"] or entries[index]["enrolled"][1:]
        for kind in KINDS:
            own = signature_of(photo_path(args.gallery, index, entries[index]["enrolled"][0]), kind)
            impostor = signature_of(photo_path(args.gallery, other, entries[other]["enrolled"][0]), kind)
            for shot in queries:
                query = signature_of(photo_path(args.gallery, index, shot), kind)
                rows[(kind, entries[index]["family"], shot.split("-")[0])].append(
                    (explained_matches(query, own), explained_matches(query, impostor)))
    lines = []
    for kind in KINDS:
        worst = max(imp for (k, _, _), got in rows.items() if k == kind for _, imp in got)
        groups = sorted(key for key in rows if key[0] == kind)
        for key in groups + [(kind, "all", "all")]:
            got = rows[key] if key in rows else [x for g in groups for x in rows[g]]
            own, imp = np.array(got).T
            lines.append({"kind": kind, "family": key[1], "light": key[2], "queries": len(got),
                          "own_median": float(np.median(own)), "impostor_median": float(np.median(imp)),
                          "impostor_max": int(worst), "found": round(float((own > worst).mean()), 3)})
            print("chromaticity " + " ".join(f"{k}={v}" for k, v in lines[-1].items()), flush=True)
    if args.out:
        args.out.write_text(json.dumps({"machine": registry.machine(), "command": portable_text(" ".join(sys.argv)),
                                        "role": args.role, "rows": lines}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
