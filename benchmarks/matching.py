"""Time one signature comparison (thesis Table 3.7): one query against N candidates.

Synthetic signatures: 500 keypoints in clustered, SIFT-like layouts (blobs of detections, some
keypoints duplicated at one position with another orientation), random unit descriptors; the
first candidate is the query's true photo (a share of its keypoints re-detected, moved by a
similarity, with noisy descriptors), every other candidate has a few planted true matches.
Single thread (OpenBLAS and FAISS). Median over repeats of (time for all candidates) / N.

    python benchmarks/matching.py [--candidates 200] [--keypoints 500] [--repeats 7]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import faiss  # noqa: E402
import numpy as np  # noqa: E402

try:
    import indexer  # noqa: F401
except ImportError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from indexer.core.matching import (  # noqa: E402
    bow_distance,
    geometric_verification,
    lowe_ratio,
    match_table,
    nearest_neighbours,
    spatial_neighbours,
)

# Thesis Table 3.7: mean single-comparison time (ms), single thread, Intel Core i7-6700K 4.00GHz.
THESIS_MS = {"BoW": 0.002, "LR": 131.499, "GV": 179.387}


def unit(rng: np.random.Generator, n: int, dim: int = 128) -> np.ndarray:
    x = rng.standard_normal((n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def layout(rng: np.random.Generator, n: int, size=(1000.0, 750.0)) -> np.ndarray:
    """(n, 4) keypoints: Gaussian blobs of detections, 10 % duplicated positions, SIFT sizes."""
    n_blobs = max(1, n // 25)
    centres = rng.random((n_blobs, 2)) * size
    spread = rng.uniform(10, 40, n_blobs)
    blob = rng.integers(0, n_blobs, n)
    xy = centres[blob] + rng.standard_normal((n, 2)) * spread[blob, None]
    xy = np.clip(xy, 0, np.asarray(size) - 1)
    duplicated = rng.random(n) < 0.1
    xy[duplicated] = xy[rng.integers(0, n, duplicated.sum())]
    sizes = rng.lognormal(1.5, 0.5, n)
    angles = rng.uniform(0, 360, n)
    return np.column_stack([xy, sizes, angles]).astype(np.float32)


def similarity(xy: np.ndarray, degrees: float, scale: float, shift) -> np.ndarray:
    a = np.deg2rad(degrees)
    rotation = scale * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return xy @ rotation.T + np.asarray(shift)


def candidates(rng, kp_q, desc_q, n: int, n_kp: int, shared_true: float, planted: int):
    """n database signatures; the first is the true photo."""
    out = []
    for c in range(n):
        kp = layout(rng, n_kp)
        desc = unit(rng, n_kp)
        k = int(shared_true * n_kp) if c == 0 else planted
        src = rng.choice(len(kp_q), k, replace=False)
        if c == 0:  # re-detected keypoints keep their layout (moved by a similarity)
            kp[:k, :2] = similarity(kp_q[src, :2], 8.0, 1.05, (20.0, -15.0))
        noisy = desc_q[src] + 0.3 * unit(rng, k) / np.sqrt(2)
        desc[:k] = noisy / np.linalg.norm(noisy, axis=1, keepdims=True)
        out.append((kp, desc))
    return out


def per_comparison_ms(fn, items, repeats: int) -> tuple[float, float]:
    """Median over repeats of the wall and the thread CPU time per item, in ms."""
    fn(items[0])  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.thread_time()
        for item in items:
            fn(item)
        wall.append((time.perf_counter() - start) / len(items))
        cpu.append((time.thread_time() - start_cpu) / len(items))
    return float(np.median(wall) * 1e3), float(np.median(cpu) * 1e3)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", type=int, default=200)
    parser.add_argument("--keypoints", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.candidates < 1 or args.keypoints < 2 or args.repeats < 1:
        parser.error("--candidates, --repeats must be >= 1 and --keypoints >= 2")
    faiss.omp_set_num_threads(1)

    rng = np.random.default_rng(args.seed)
    kp_q, desc_q = layout(rng, args.keypoints), unit(rng, args.keypoints)
    db = candidates(rng, kp_q, desc_q, args.candidates, args.keypoints, shared_true=0.3, planted=5)
    db_neighbours = [spatial_neighbours(kp) for kp, _ in db]  # computed once, at indexing time
    nb_q = spatial_neighbours(kp_q)  # computed once per query
    bows = np.abs(rng.standard_normal((args.candidates, 1000))).astype(np.float32)
    bows /= np.linalg.norm(bows, axis=1, keepdims=True)
    items = [(kp, desc, nb) for (kp, desc), nb in zip(db, db_neighbours)]

    lr_scores = [lowe_ratio(desc_q, desc).score for _, desc, _ in items]
    gv_scores = [geometric_verification(kp_q, desc_q, kp, desc, neighbours_q=nb_q, neighbours_db=nb).score
                 for kp, desc, nb in items]

    def both(item):
        kp, desc, nb = item
        table = match_table(desc_q, desc)
        return (lowe_ratio(desc_q, desc, table=table),
                geometric_verification(kp_q, desc_q, kp, desc, table=table, neighbours_q=nb_q, neighbours_db=nb))

    rows = [
        ("BoW l2² (1 vs all, per candidate)", None, "BoW"),
        ("descriptor NN, numpy GEMM (match_table)", lambda it: match_table(desc_q, it[1]), None),
        ("descriptor NN, numpy GEMM k=2 (nearest_neighbours)", lambda it: nearest_neighbours(desc_q, it[1]), None),
        ("descriptor NN, faiss.knn k=2", lambda it: faiss.knn(desc_q, it[1], 2), None),
        ("descriptor NN, faiss.knn k=2 + reverse k=1", lambda it: (faiss.knn(desc_q, it[1], 2), faiss.knn(it[1], desc_q, 1)), None),
        ("spatial kNN of one image (alpha=15)", lambda it: spatial_neighbours(it[0]), None),
        ("LR (ratio 0.8)", lambda it: lowe_ratio(desc_q, it[1]), "LR"),
        ("GV, db neighbours precomputed (service path)",
         lambda it: geometric_verification(kp_q, desc_q, it[0], it[1], neighbours_q=nb_q, neighbours_db=it[2]), "GV"),
        ("GV, everything per call (cold)", lambda it: geometric_verification(kp_q, desc_q, it[0], it[1]), "GV"),
        ("LR + GV sharing one match_table", both, None),
    ]
    results = []
    for name, fn, thesis in rows:
        if fn is None:  # BoW: one call scores all candidates
            bow_items = [None] * 20
            wall, cpu = per_comparison_ms(lambda _: bow_distance(bows[0], bows), bow_items, args.repeats)
            wall, cpu = wall / args.candidates, cpu / args.candidates
        else:
            wall, cpu = per_comparison_ms(fn, items, args.repeats)
        results.append((name, wall, cpu, thesis))

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"One query vs {args.candidates} candidates of {args.keypoints} keypoints, single thread, "
          f"median of {args.repeats} repeats; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, load average {load:.1f}; numpy {np.__version__}, faiss {faiss.__version__}")
    print("CPU = this thread's CPU time (robust to other processes on a shared machine); wall = elapsed.")
    print(f"{'comparison':<52} {'CPU ms':>8} {'wall ms':>8} {'thesis ms':>10} {'speed-up (CPU)':>15}")
    for name, wall, cpu, thesis in results:
        ref = THESIS_MS.get(thesis) if thesis else None
        ref_text = f"{ref:>10.3f}" if ref else f"{'':>10}"
        gain = f"{ref / cpu:>14.0f}x" if ref and cpu > 0 else f"{'':>15}"
        digits = 4 if cpu < 0.01 else 3
        print(f"{name:<52} {cpu:>8.{digits}f} {wall:>8.{digits}f} {ref_text} {gain}")
    print(f"true candidate: LR score {lr_scores[0]} (best other {max(lr_scores[1:], default=0)}), "
          f"GV score {gv_scores[0]} (best other {max(gv_scores[1:], default=0)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
