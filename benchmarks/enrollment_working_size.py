"""What a smaller enrollment working size costs in retrieval, and what it saves in memory: the
held-out test surfaces enrolled (detected) at a long side of `--enroll-sides` pixels, searched the
way the service searches them (BoW top 200 → service GV) by their photos detected at the query
working size (1,280 px), as `barkid serve` detects every query.

    .venv/bin/python benchmarks/enrollment_working_size.py [--bars $BARKID_DATA_ROOT/bars]
        [--forests harsh] [--enroll-sides 1600 1280] [--detection banded whole] [--descriptor sift]
        [--max-surfaces N]
        [--work $BARKID_DATA_ROOT/enrollsize] [--out results.json]

Why: SIFT's pyramid (its first octave at twice the frame, 11 float images an octave) is what a
photo's enrollment costs in memory, ~430 MB at the 1,600 × 1,200 frame
(`benchmarks/photo_memory_stages.py`); it grows with the frame's pixels. Every signature goes
through the service's own pipeline (`compute_signatures` at the preset with `max_side` set: the
working-size downsizing, CLAHE, the bark mask), so a row is what re-enrolling every photo at that
working size would give.

Per forest (BARS/<forest>-crops, its splits.json): per enrollment side, a vocabulary (k = 1000,
seed 0) trained on the train surfaces at that side, the database every photo of the test surfaces
at that side, every test photo a query at the query side. Protocols as
`benchmarks/query_working_size.py`: *all photos* (P@1, mAP; the query's own photo left out) and
*side → front* (side-lit queries against the front-lit photos, what `benchmarks/service_accuracy.py`
serves). Prints one line per (forest, side, detection), a table with each one's SIFT pyramid (MB),
and, where a side ran both detections, the share of the whole frame's keypoints that the bands
found too (`detection_agreement`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.detector_choice import cpu_model  # noqa: E402
from benchmarks.query_working_size import FRONT_POSE, SIDE_POSES, pose_of, search  # noqa: E402
from indexer.core import matching  # noqa: E402
from indexer.core.keypoints import WORKING_ASPECT, detection_bands  # noqa: E402
from indexer.core.signatures import DETECT_MAX_PIXELS, compute_signatures, make_backend, preset  # noqa: E402
from indexer.core.vocabulary import train_vocabulary  # noqa: E402
from indexer.pipeline.evaluation import retrieval_metrics  # noqa: E402
from indexer.pipeline.evaluation.datasets import load_dataset  # noqa: E402
from indexer.serving.defaults import DEFAULT_CANDIDATES, GV_ALPHA, QUERY_MAX_SIDE  # noqa: E402
from models.paths import data_root  # noqa: E402

# OpenCV SIFT's detection: the frame doubled, 3 layers an octave (6 Gaussian + 5 DoG float images),
# each octave a quarter of the one before.
PYRAMID_IMAGES = 11
# The enrollment detections compared: in bands of the served size, or the whole frame at once.
DETECTIONS: dict[str, int | None] = {"banded": DETECT_MAX_PIXELS, "whole": None}


def pyramid_mb(side: int, detect_max_pixels: int | None) -> float:
    """The SIFT detection pyramid of the largest frame at a working side (side × side·3/4), MB: of
    its largest band when it is detected in bands (`detection_bands`)."""
    shape = (int(round(side / WORKING_ASPECT)), side)
    axis, bands = detection_bands(shape, detect_max_pixels)
    pixels = max(hi - lo for lo, hi, _, _ in bands) * shape[1 - axis]
    return PYRAMID_IMAGES * 4 * (4 * pixels) * 4 / 3 / 2**20


def side_row(forest: str, side: int, detection: str, queries, database, vocabulary, surfaces, poses, candidates) -> dict:
    """P@1 and mAP of every query against the database, and side → front P@1."""
    db_bows = np.stack([s.bow for s in database])
    db_neighbours = [matching.spatial_neighbours(s.keypoints, GV_ALPHA) for s in database]
    front = np.flatnonzero(poses == FRONT_POSE)
    all_scores, all_relevant, side_hits, side_total = [], [], 0, 0
    for q, query in enumerate(tqdm(queries, desc=f"{forest} enrolled at {side}", unit="query", mininterval=1.0)):
        keypoints = len(query)
        columns = np.delete(np.arange(len(database)), q)
        score, _ = search(query, keypoints, vocabulary, database, db_bows, db_neighbours, columns, candidates)
        all_scores.append(score)
        all_relevant.append(surfaces[columns] == surfaces[q])
        if poses[q] in SIDE_POSES:
            score_f, _ = search(query, keypoints, vocabulary, database, db_bows, db_neighbours, front, candidates)
            side_hits += int(surfaces[front[int(np.argmax(score_f))]] == surfaces[q])
            side_total += 1
    summary = retrieval_metrics.summarise(all_scores, all_relevant)
    return {"forest": forest, "enroll_side": side, "detection": detection, "query_side": QUERY_MAX_SIDE, "queries": len(queries),
            "p1": summary["p_at_1"], "map": summary["map"], "side_front_p1": side_hits / max(1, side_total),
            "side_queries": side_total, "keypoints_mean": float(np.mean([len(s) for s in database])),
            "pyramid_mb": round(pyramid_mb(side, DETECTIONS[detection]))}


def run_forest(args: argparse.Namespace, forest: str) -> list[dict]:
    dataset = load_dataset(args.bars / f"{forest}-crops")
    backend, conf = make_backend(args.descriptor, "int8"), preset(args.descriptor)
    tests = dataset.split("test")
    test = dataset.photos_of(tests[: args.max_surfaces] if args.max_surfaces else tests)
    train = [(i.path, i.mask_path) for i in dataset.photos_of(dataset.split("train"))]
    items = [(i.path, i.mask_path) for i in test]
    cache = args.work / "signatures"
    surfaces = np.array([i.surface_id for i in test])
    poses = np.array([pose_of(i) for i in test])
    rows, databases = [], {}
    for side, detection in ((side, detection) for side in args.enroll_sides for detection in args.detection):
        enrolled = replace(conf, max_side=side, detect_max_pixels=DETECTIONS[detection])
        vocabulary = train_vocabulary([s.descriptors for s in compute_signatures(
            train, backend, enrolled, cache_dir=cache, desc=f"{forest} vocabulary at {side}")],
            k=args.k, seed=0, descriptor_model=backend.model_id)
        database = compute_signatures(items, backend, enrolled, vocabulary, cache_dir=cache,
                                      desc=f"{forest} database at {side}, {detection}")
        queries = compute_signatures(items, backend, replace(conf, max_side=min(side, QUERY_MAX_SIDE)), vocabulary,
                                     cache_dir=cache, desc=f"{forest} queries")
        databases[side, detection] = database
        row = side_row(forest, side, detection, queries, database, vocabulary, surfaces, poses, args.candidates)
        rows.append(row)
        print(f"enrollment_working_size forest={forest} enroll_side={side} detection={detection} p1={row['p1']:.3f} map={row['map']:.3f} "
              f"side_front_p1={row['side_front_p1']:.3f} pyramid_mb={row['pyramid_mb']}", flush=True)
    for side in args.enroll_sides:
        if (side, "banded") in databases and (side, "whole") in databases:
            shares = [keypoints_in_common(a, b) for a, b in zip(databases[side, "banded"], databases[side, "whole"])]
            print(f"detection_agreement forest={forest} enroll_side={side} photos={len(shares)} "
                  f"identical_mean={np.mean(shares):.4f} identical_min={np.min(shares):.3f}", flush=True)
    return rows


def keypoints_in_common(ours, reference) -> float:
    """The share of `reference`'s keypoints (x, y, size, angle to 1e-3) that `ours` has too."""
    theirs = {tuple(k) for k in np.round(reference.keypoints, 3).tolist()}
    return len(theirs & {tuple(k) for k in np.round(ours.keypoints, 3).tolist()}) / max(1, len(theirs))


def table(rows: list[dict]) -> str:
    lines = ["| forest | enrolled at (long side) | detection | queried at | queries | P@1 | mAP | side → front P@1 | "
             "keypoints / photo | SIFT pyramid MB (4:3 frame) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['forest']} | {r['enroll_side']} | {r['detection']} | {r['query_side']} | {r['queries']} | {r['p1']:.3f} | "
                     f"{r['map']:.3f} | {r['side_front_p1']:.3f} ({r['side_queries']}) | {r['keypoints_mean']:.0f} | "
                     f"{r['pyramid_mb']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bars", type=Path, default=data_root() / "bars")
    parser.add_argument("--forests", nargs="+", default=["harsh"])
    parser.add_argument("--enroll-sides", type=int, nargs="+", default=[1600, 1280])
    parser.add_argument("--detection", nargs="+", choices=sorted(DETECTIONS), default=["banded"],
                        help="SIFT's detection at enrollment: in bands (served) or the whole frame at once")
    parser.add_argument("--descriptor", default="sift")
    parser.add_argument("--candidates", type=int, default=DEFAULT_CANDIDATES)
    parser.add_argument("--k", type=int, default=1000)
    parser.add_argument("--max-surfaces", type=int, help="only the first N test surfaces")
    parser.add_argument("--work", type=Path, default=data_root() / "enrollsize")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    if any(side < 64 for side in args.enroll_sides):
        parser.error("--enroll-sides must be at least 64")
    from threadpoolctl import threadpool_limits

    started = time.time()
    with threadpool_limits(limits=1, user_api="blas"):  # as the service: one BLAS thread per query
        rows = [row for forest in args.forests for row in run_forest(args, forest)]
    print(f"\nCPU: {cpu_model()}; {os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.1f}; "
          f"{args.descriptor}; candidates {args.candidates}; {time.time() - started:.0f} s\n")
    print(table(rows))
    out = args.out or args.work / "results.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"command": " ".join(sys.argv), "cpu": cpu_model(), "load_average": os.getloadavg(),
                               "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
