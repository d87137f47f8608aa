"""Where a novel-surface threshold can go: per query photo, its best GV score against the photos
of *other* surfaces (what a photo of a never-enrolled surface scores against a database) and
against the other photos of its own surface.

The default threshold of the service (`indexer.serving.defaults.DEFAULT_THRESHOLD`, used until `barkid
calibrate` runs) sits between the two. Reads the signatures `barkid eval` cached (same presets).

    python benchmarks/impostor_scores.py DATA --cache EVAL_CACHE [--descriptor deepbark]
        [--weights-dir DIR] [--split test] [--max-surfaces 50] [--gv-alpha 10] [--gv-rho 0.2]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from indexer import MAX_IMAGE_PIXELS  # noqa: E402,F401  (decode limit before cv2)

# isort: split

from tqdm import tqdm  # noqa: E402

from indexer.core.matching import batched_geometric_verification, spatial_neighbours  # noqa: E402
from indexer.core.signatures import compute_signatures, make_backend, preset  # noqa: E402
from indexer.pipeline.evaluation.datasets import load_dataset  # noqa: E402
from indexer.pipeline.evaluation.fusion import score_gap  # noqa: E402
from indexer.pipeline.evaluation.retrieval import limit_surfaces as _limit_surfaces  # noqa: E402
from indexer.pipeline.evaluation.retrieval import relevance  # noqa: E402
from indexer.serving.defaults import GV_ALPHA, GV_RHO  # noqa: E402


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("data", type=Path, help="a `barkid align` output (or any `barkid eval` dataset)")
    parser.add_argument("--cache", type=Path, required=True, help="`barkid eval --cache` folder")
    parser.add_argument("--descriptor", default="deepbark")
    parser.add_argument("--weights-dir", type=Path, default=None)
    parser.add_argument("--split", default="test")
    parser.add_argument("--max-surfaces", type=int, default=50)
    parser.add_argument("--gv-alpha", type=int, default=GV_ALPHA)
    parser.add_argument("--gv-rho", type=float, default=GV_RHO)
    args = parser.parse_args(argv)
    dataset = load_dataset(args.data, seed=0)
    surfaces = _limit_surfaces(dataset, dataset.split(args.split), args.max_surfaces, 0)  # as `barkid eval`
    items = dataset.photos_of(surfaces)
    backend = make_backend(args.descriptor, "int8", args.weights_dir)
    sigs = compute_signatures([(i.path, i.mask_path) for i in items], backend, preset(args.descriptor),
                              cache_dir=args.cache / "signatures", progress=True)
    neighbours = [spatial_neighbours(s.keypoints, args.gv_alpha) for s in sigs]
    scores = np.full((len(sigs), len(sigs)), np.nan)  # (Q, Q), NaN on the diagonal
    for q in tqdm(range(len(sigs)), desc="queries", unit="query"):
        others = [j for j in range(len(sigs)) if j != q]
        found = batched_geometric_verification(sigs[q].keypoints, sigs[q].descriptors, neighbours[q],
                                               [(sigs[j].descriptors, neighbours[j]) for j in others],
                                               args.gv_alpha, args.gv_rho)
        scores[q, others] = [len(p) for p in found]
    gap = score_gap(scores, relevance(items, items))
    impostor, genuine = gap["impostor_best"], gap["genuine_best"]
    print(f"{args.descriptor} α={args.gv_alpha} ρ={args.gv_rho:g}, {gap['queries']} queries of {len(surfaces)} surfaces")
    print(f"best score against other surfaces: max {impostor['max']:g}, p99 {impostor['p99']:g}, "
          f"median {impostor['median']:g}")
    print(f"best score against its own surface: min {genuine['min']:g}, p1 {genuine['p1']:g}, "
          f"median {genuine['median']:g}")
    print(f"the default threshold's rule (geometric middle above the highest impostor): {gap['threshold']:g}, "
          f"reached by {gap['known_rate']:.3f} of the queries' own best")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
