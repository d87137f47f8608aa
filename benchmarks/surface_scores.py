"""How a tree's score is made from its photos' GV scores, measured as the service meets it:
enroll each surface from its front-lit photos, identify its side-lit ones, calibrate.

Reads the GV score matrices `barkid eval --fusion A+B --scoring gv --cache CACHE` left in CACHE
(the same settings again: nothing is scored twice) and, per tree score, replays the decision:

- enrolled: the front-lit photos of the test surfaces, grouped by surface and tree;
- queries: their side-lit photos; a query's never-enrolled twin is the same photo with its own
  tree left out of the database (what a photo of an unknown tree meets);
- the queries of half the trees (seeded) calibrate the threshold and the tree margin with
  `barkid calibrate`'s rules (`threshold_from_scores`, `margin_from_scores`, 1 % of the
  never-enrolled twins); the other half are counted: `right` = best tree is its own, at or above
  the threshold and the margin ahead of the second; `novel_ok` = the twin is below the threshold.

Tree scores compared: a surface scores the mean of its best P photos (`ranking.surface_score`;
P = 1 is the best photo alone), a tree its best surface; for SIFT, the learned descriptor and
their sum.

    python benchmarks/surface_scores.py DATA --cache CACHE --weights-dir DIR [--fusion sift+deepbark]
        [--photos 1,2,3] [--normalise SPEC] [--seed 0] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from indexer import MAX_IMAGE_PIXELS  # noqa: E402,F401  (decode limit before cv2)

# isort: split

from indexer.pipeline.calibrate import margin_from_scores, threshold_from_scores  # noqa: E402
from indexer.pipeline.evaluation.conf import EvalConf  # noqa: E402
from indexer.pipeline.evaluation.datasets import load_dataset  # noqa: E402
from indexer.pipeline.evaluation.fusion import signature_pair  # noqa: E402
from indexer.pipeline.evaluation.retrieval import Runner, limit_surfaces, setup_descriptor  # noqa: E402
from indexer.serving.defaults import GV_ALPHA, GV_RHO  # noqa: E402
from indexer.serving.ranking import surface_score  # noqa: E402

FRONT = "_front_"  # the synth renderer's front-lit poses


def tree_scores(row: np.ndarray, enrolled: np.ndarray, surface: np.ndarray, tree: np.ndarray,
                photos: int) -> dict[str, float]:
    """tree -> its score for one query: row (n,) the query's GV scores against every photo,
    enrolled (m,) the indices of the enrolled photos."""
    per_surface: dict[str, list[float]] = {}
    for j in enrolled:
        per_surface.setdefault(surface[j], []).append(float(row[j]))
    out: dict[str, float] = {}
    for s, scores in per_surface.items():
        t = tree[enrolled[surface[enrolled] == s][0]]
        out[t] = max(out.get(t, -np.inf), surface_score(scores, photos))
    return out


def replay(matrix: np.ndarray, items: list, photos: int, seed: int) -> dict[str, float]:
    """The service's decision on side-lit queries against front-lit enrolments (see the module
    docstring); matrix (n, n) GV scores of the photos `items` against each other."""
    surface = np.array([i.surface_id for i in items])
    tree = np.array([i.tree_id for i in items])
    front = np.array([FRONT in i.path.name for i in items])
    enrolled, queries = np.where(front)[0], np.where(~front)[0]
    trees = sorted(set(tree))
    rng = np.random.default_rng(seed)
    calibrating = set(rng.choice(trees, len(trees) // 2, replace=False).tolist())
    own_first, best, second, twin = [], [], [], []
    for q in queries:
        scores = tree_scores(matrix[q], enrolled, surface, tree, photos)
        ranked = sorted(scores.items(), key=lambda kv: -kv[1])
        others = [v for t, v in ranked if t != tree[q]]
        own_first.append(ranked[0][0] == tree[q])
        best.append(ranked[0][1])
        second.append(ranked[1][1] if len(ranked) > 1 else 0.0)
        twin.append(others[:2] + [0.0] * (2 - len(others[:2])))
    own_first, best, second, twin = map(np.asarray, (own_first, best, second, twin))
    cal = np.array([tree[q] in calibrating for q in queries])
    pos, neg = np.c_[best[cal], second[cal]], twin[cal]
    threshold = threshold_from_scores(pos[:, 0], neg[:, 0]).threshold
    margin = margin_from_scores(pos, neg, threshold)["min_margin"]
    ev = ~cal
    right = own_first[ev] & (best[ev] >= threshold) & (best[ev] - second[ev] >= margin)
    return {"right": float(right.mean()), "novel_ok": float((twin[ev][:, 0] < threshold).mean()),
            "threshold": float(threshold), "min_margin": float(margin),
            "counted_queries": int(ev.sum()), "calibration_queries": int(cal.sum())}


def data_arguments(description: str) -> argparse.ArgumentParser:
    """A parser with the options every replay of fused test photos takes: DATA, --cache,
    --weights-dir, --fusion, --normalise, --train-split, --json."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("data", type=Path, help="a `barkid align` output or crop folder tree (`barkid eval` DATA)")
    parser.add_argument("--cache", type=Path, required=True, help="the `barkid eval --cache` folder")
    parser.add_argument("--weights-dir", type=Path, default=None)
    parser.add_argument("--fusion", default="sift+deepbark")
    parser.add_argument("--normalise", default=None)
    parser.add_argument("--train-split", default="validation", help="as the `barkid eval` run (default validation)")
    parser.add_argument("--json", type=Path, default=None)
    return parser


def held_out_photos(args: argparse.Namespace):
    """(runner, the test photos, both descriptors' signatures of them: cached, same keypoints)
    of the parsed `data_arguments`."""
    names = tuple(args.fusion.split("+"))
    conf = EvalConf(descriptors=names, scorings=("gv",), train_split=args.train_split, fusion=names,
                    gv_alpha=GV_ALPHA, gv_rho=GV_RHO, weights_dir=args.weights_dir, cache_dir=args.cache,
                    normalise=args.normalise, progress=False)
    dataset = load_dataset(args.data, seed=conf.seed)
    runner = Runner(dataset, conf, args.cache.parent)
    items = dataset.photos_of(limit_surfaces(dataset, dataset.split(conf.split), conf.max_surfaces, conf.seed))
    sigs = signature_pair(runner, tuple(setup_descriptor(n, conf) for n in names), items, conf.split)
    return runner, items, sigs


def main(argv: list[str]) -> int:
    parser = data_arguments(__doc__.split("\n")[0])
    parser.add_argument("--photos", default="1,2,3", help="comma list of P (photos per surface score)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    names = tuple(args.fusion.split("+"))
    runner, items, sigs = held_out_photos(args)
    scored = runner.fused_scores(sigs, sigs, np.arange(len(items)), desc="scores")
    if runner.pairs:
        print(f"scored {runner.pairs} pairs that were not cached", file=sys.stderr)
    matrices = {names[0]: scored["a"]["gv"], names[1]: scored["b"]["gv"]}
    matrices["sum"] = matrices[names[0]] + matrices[names[1]]
    print(f"{args.data} | {len(items)} photos, GV α={GV_ALPHA} ρ={GV_RHO:g}, seed {args.seed}")
    print("| score | photos per surface | right | never-enrolled novel | threshold | margin |")
    print("|---|---|---|---|---|---|")
    out = []
    for name, matrix in matrices.items():
        for photos in (int(p) for p in args.photos.split(",")):
            row = {"score": name, "photos": photos, **replay(matrix, items, photos, args.seed)}
            out.append(row)
            print(f"| {name} | {photos} | {row['right']:.3f} | {row['novel_ok']:.3f} | {row['threshold']:g} | "
                  f"{row['min_margin']:g} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"data": str(args.data), "rows": out}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
