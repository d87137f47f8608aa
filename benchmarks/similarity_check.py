"""The similarity check after GV against GV's count, as the service meets it: enroll each surface
from its front-lit photos, identify its side-lit ones (`surface_scores.replay`: a query's
never-enrolled twin is the same photo with its own tree out of the database; threshold and margin
by `barkid calibrate`'s rules on half the trees, counted on the other half).

Per query and front-lit photo: GV of SIFT and of the learned descriptor at the same keypoints
(service α, ρ; `batched_geometric_verification`, as the service), then `similarity_check` on each
descriptor's matches and on both together (the served fusion), at each tolerance.

    python benchmarks/similarity_check.py DATA --cache CACHE [--weights-dir DIR] [--tolerance 0.027,0.04]
        [--seeds 0,1,2] [--json OUT.json]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from indexer import MAX_IMAGE_PIXELS  # noqa: E402,F401  (decode limit before cv2)

# isort: split

from surface_scores import FRONT, data_arguments, held_out_photos, replay, tree_scores  # noqa: E402

from indexer.core.matching import batched_geometric_verification, similarity_check, spatial_neighbours  # noqa: E402
from indexer.serving.defaults import GV_ALPHA, GV_RHO, GV_SIMILARITY_TOLERANCE  # noqa: E402


def score_matrices(sigs, front: np.ndarray, tolerances: tuple[float, ...], names: tuple[str, str]) -> dict:
    """{score name: (n, n)} for the side-lit rows against the front-lit columns (0 elsewhere)."""
    n = len(front)
    enrolled, queries = np.where(front)[0], np.where(~front)[0]
    out: dict[str, np.ndarray] = {}

    def put(key: str, q: int, j: int, value: float) -> None:
        out.setdefault(key, np.zeros((n, n), np.float32))[q, j] = value

    neighbours = [[spatial_neighbours(s.keypoints, GV_ALPHA) for s in side] for side in sigs]
    started = time.time()
    for count, q in enumerate(queries):
        verified, mutual = [], []
        for side, nbs in zip(sigs, neighbours):
            found: list[np.ndarray] = []
            verified.append(batched_geometric_verification(
                side[q].keypoints, side[q].descriptors, nbs[q], [(side[j].descriptors, nbs[j]) for j in enrolled],
                GV_ALPHA, GV_RHO, putative=found))
            mutual.append(found)
        kp_q = sigs[0][q].keypoints
        for col, j in enumerate(enrolled):
            kp_j = sigs[0][j].keypoints
            put("gv_sum", q, j, sum(len(v[col]) for v in verified))
            for t in tolerances:
                for name, v, m in zip(names, verified, mutual):
                    put(f"check_{t:g}_{name}", q, j, similarity_check(kp_q, kp_j, v[col], m[col], t).score)
                both = similarity_check(kp_q, kp_j, np.concatenate([v[col] for v in verified]),
                                        np.concatenate([m[col] for m in mutual]), t)
                put(f"check_{t:g}_fused", q, j, both.score)
        if count % 50 == 0:
            print(f"query {count}/{len(queries)}, {time.time() - started:.0f} s", file=sys.stderr, flush=True)
    return out


def bounds(matrix: np.ndarray, items: list, photos: int = 2) -> dict[str, float]:
    """Highest score a side-lit photo reaches against other trees, lowest against its own."""
    surface = np.array([i.surface_id for i in items])
    tree = np.array([i.tree_id for i in items])
    front = np.array([FRONT in i.path.name for i in items])
    enrolled = np.where(front)[0]
    own, other = [], []
    for q in np.where(~front)[0]:
        scores = tree_scores(matrix[q], enrolled, surface, tree, photos)
        own.append(scores.get(tree[q], 0.0))
        other.append(max(v for t, v in scores.items() if t != tree[q]))
    return {"impostor_max": float(max(other)), "genuine_min": float(min(own)),
            "genuine_p5": float(np.percentile(own, 5))}


def main(argv: list[str]) -> int:
    parser = data_arguments(__doc__.split("\n")[0])
    parser.add_argument("--tolerance", default=f"{GV_SIMILARITY_TOLERANCE:g}", help="comma list (default the service's)")
    parser.add_argument("--seeds", default="0,1,2", help="seeds of the calibration half")
    args = parser.parse_args(argv)
    names = tuple(args.fusion.split("+"))
    tolerances = tuple(float(t) for t in args.tolerance.split(","))
    _, items, sigs = held_out_photos(args)
    front = np.array([FRONT in i.path.name for i in items])
    matrices = score_matrices(sigs, front, tolerances, names)
    print(f"{args.data} | {len(items)} photos, {int(front.sum())} front-lit enrolled, {int((~front).sum())} side-lit "
          f"queries; GV α={GV_ALPHA} ρ={GV_RHO:g}; seeds {args.seeds}")
    print("| score | right (mean; per seed) | never-enrolled novel | highest never-enrolled | lowest own |")
    print("|---|---|---|---|---|")
    rows = []
    for key in sorted(matrices):
        runs = [replay(matrices[key], items, 2, int(seed)) for seed in args.seeds.split(",")]
        row = {"score": key, "runs": runs, "right": float(np.mean([r["right"] for r in runs])),
               "novel_ok": float(np.mean([r["novel_ok"] for r in runs])), **bounds(matrices[key], items)}
        rows.append(row)
        print(f"| {key} | {row['right']:.3f} ({' / '.join(format(r['right'], '.3f') for r in runs)}) | "
              f"{row['novel_ok']:.3f} | {row['impostor_max']:g} | {row['genuine_min']:g} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"data": str(args.data), "tolerances": tolerances, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
