"""Identification latency per stage at 1k and 10k enrolled photos, against the thesis's 35.9 s.

    .venv/bin/python benchmarks/identify.py [--sizes 1000 10000] [--queries 12] [--repeats 2]
                                            [--descriptor auto] [--work-dir /tmp/barkid-bench]
                                            [--out results.json]

The database holds the real signatures of a synthetic forest (`indexer.synth`, cropped with its
manifest) plus *filler* images up to the size: synthesised signatures (500 keypoints from a pool
of real-looking layouts, random uint8 descriptors, random sparse l2-normalised BoW vectors), so
that BoW search, candidate loading and GV cost what they would with that many photos. Queries
are held-out real photos of enrolled surfaces, run through `Identifier.identify` as the service
does (decode → signature → BoW top-200 → GV → aggregation); each query is checked to find its
tree at rank 1. Reported: p50 / p95 per stage (wall ms), the CPU time per query (all threads of
the process: on an idle machine the wall time is at most this with one thread), and the thesis's
time per query (35.896 s: GV on 200 BoW candidates, thesis §3.7) divided by our p50.

The target is p50 ≤ 400 ms at 10k with the int8 DeepBark model (`--descriptor auto` uses it
when its weights are shipped, else SIFT). The machine's load average is printed with the
results: on a shared machine the wall figures include waiting for the CPU (run with
OPENBLAS_NUM_THREADS=1 there: multi-threaded GEMMs wait for each other's busy core).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sqlalchemy import insert  # noqa: E402
from tqdm import tqdm  # noqa: E402

THESIS_SECONDS_PER_QUERY = 35.896  # thesis §3.7: GV on the 200 BoW candidates + BoW preselection
STAGES = ("decode", "signature", "geo_filter", "bow_search", "load", "gv", "aggregate", "total")
QUERY_POSES = ("left_3", "right_3")


def pose_of(path: Path) -> str:
    return path.stem.split("_", 2)[-1]


def prepare_photos(work: Path, trees: int, seed: int) -> tuple[list, list]:
    """Synthetic forest photos, cropped: (enrolled PhotoItems, held-out query PhotoItems)."""
    from indexer.pipeline.photos import crop_synth_dataset, discover_photos
    from indexer.synth import SynthConf
    from indexer.synth import main as synth_main

    synth = work / f"synth-{trees}-{seed}"
    if not (synth / "manifest.json").exists():
        shutil.rmtree(synth, ignore_errors=True)
        synth_main(SynthConf(trees=trees, seed=seed, distractors=0, workers=min(2, os.cpu_count() or 1)), synth)
    crops = crop_synth_dataset(synth, work / f"crops-{trees}-{seed}", progress=True)
    items = discover_photos(crops, progress=False)
    queries = [i for i in items if pose_of(i.path) in QUERY_POSES]
    enrolled = [i for i in items if pose_of(i.path) not in QUERY_POSES]
    return enrolled, queries


def synthetic_bows(rng: np.random.Generator, n: int, k: int, words: int = 300) -> np.ndarray:
    """(n, k) float32 sparse non-negative l2-normalised vectors (like TF-IDF BoWs of 500 keypoints)."""
    bows = np.zeros((n, k), np.float32)
    for row in bows:
        chosen = rng.choice(k, words, replace=False)
        row[chosen] = rng.random(words).astype(np.float32) + 0.1
    bows /= np.linalg.norm(bows, axis=1, keepdims=True)
    return bows


def add_filler(store, identifier, n_filler: int, layouts: list[np.ndarray], seed: int) -> None:
    """Insert `n_filler` synthesised images (10 per surface, 2 surfaces per tree) in bulk."""
    from indexer.core.matching import spatial_neighbours
    from indexer.store.blobs import encode_bow, encode_keypoints, encode_neighbours
    from indexer.store.schema import ImageRecord, SignatureRecord, Surface, Tree

    rng = np.random.default_rng(seed)
    neighbour_pool = [encode_neighbours(spatial_neighbours(kp, identifier.gv_alpha)) for kp in layouts]
    keypoint_pool = [encode_keypoints(kp) for kp in layouts]
    k = identifier.vocabulary.k
    chunk = 500
    for start in tqdm(range(0, n_filler, chunk), desc="filler", unit="500 photos"):
        count = min(chunk, n_filler - start)
        bows = synthetic_bows(rng, count, k)
        with store.session() as session:
            first_tree = start // 20
            trees = [Tree(external_ref=f"FILLER-tree-{t}", latitude=float(46.0 + rng.uniform(0, 1)),
                          longitude=float(-72.0 + rng.uniform(0, 1)))
                     for t in range(first_tree, (start + count - 1) // 20 + 1)]
            session.add_all(trees)
            session.flush()
            surfaces = {}
            for i in range(start, start + count):
                key = i // 10
                if key not in surfaces:
                    surfaces[key] = Surface(tree_id=trees[i // 20 - first_tree].id, label=f"FILLER-surface-{key}")
                    session.add(surfaces[key])
            session.flush()
            images = [ImageRecord(surface_id=surfaces[i // 10].id, sha256=f"{seed:08x}{i:056x}", width=944,
                                  height=399, bytes=200_000) for i in range(start, start + count)]
            session.add_all(images)
            session.flush()
            rows = []
            for j, image in enumerate(images):
                layout = int(rng.integers(len(layouts)))
                n = len(layouts[layout])
                rows.append({
                    "image_id": image.id, "descriptor_model": identifier.descriptor_model,
                    "vocabulary_version": identifier.vocabulary_version, "n": n,
                    "keypoints": keypoint_pool[layout], "descriptor_rows": n, "descriptor_cols": 128,
                    "descriptor_dtype": "uint8",
                    "descriptors": rng.integers(0, 256, (n, 128), dtype=np.uint8).tobytes(),
                    "bow": encode_bow(bows[j]), "neighbours_alpha": identifier.gv_alpha,
                    "neighbours": neighbour_pool[layout]})
            session.execute(insert(SignatureRecord), rows)
            store.bump_index_generation(session)


def build_database(work: Path, size: int, enrolled: list, backend, conf, vocabulary, rebuild: bool):
    """A store with the real photos and filler up to `size` images; returns (store, identifier)."""
    from sqlalchemy import func, select

    from indexer.pipeline.enroll import enroll_items
    from indexer.serving.identifier import Identifier
    from indexer.serving.vocabularies import save_vocabulary
    from indexer.store.blobs import decode_keypoints
    from indexer.store.database import Store
    from indexer.store.schema import ImageRecord, SignatureRecord

    folder = work / f"db-{size}-{backend.name}"
    if rebuild:
        shutil.rmtree(folder, ignore_errors=True)
    store = Store(f"sqlite:///{folder / 'barkid.sqlite'}", folder)
    with store.sessionmaker() as session:
        have = session.scalar(select(func.count()).select_from(ImageRecord))
    if have == size:
        return store, Identifier.open(store, backend=backend)
    if have:
        store.dispose()
        shutil.rmtree(folder)
        store = Store(f"sqlite:///{folder / 'barkid.sqlite'}", folder)
    save_vocabulary(store, vocabulary, signature_conf=conf)
    identifier = Identifier.open(store, backend=backend)
    real = enrolled[: min(len(enrolled), size)]
    enroll_items(identifier, real, progress=True)
    with store.sessionmaker() as session:
        layouts = []
        for row in session.scalars(select(SignatureRecord).limit(64)):
            layouts.append(decode_keypoints(row.keypoints, row.n).copy())
    # filler keypoint layouts: the real ones, topped up to 500 keypoints where they have fewer
    rng = np.random.default_rng(0)
    full = []
    for kp in layouts:
        extra = max(0, 500 - len(kp))
        more = np.c_[rng.uniform(20, 920, extra), rng.uniform(20, 380, extra),
                     rng.uniform(3, 20, extra), rng.uniform(0, 360, extra)].astype(np.float32)
        full.append(np.vstack([kp, more])[:500])
    add_filler(store, identifier, size - len(real), full, seed=size)
    identifier.ensure_consistent()
    return store, identifier


def percentiles(values: list[float]) -> tuple[float, float]:
    return float(np.percentile(values, 50)), float(np.percentile(values, 95))


def run(args: argparse.Namespace) -> dict:
    from indexer.pipeline.demo import demo_signature_conf
    from indexer.pipeline.enroll import train_vocabulary_from
    from indexer.serving.backends import resolve_backend

    work = Path(args.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    enrolled, queries = prepare_photos(work, args.trees, args.seed)
    backend = resolve_backend(args.descriptor, args.precision)
    conf = demo_signature_conf(backend.name)
    vocabulary = train_vocabulary_from(enrolled, backend, conf, k=args.k, seed=0, progress=True)
    queries = queries[: args.queries]
    results = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                           "load_average_start": os.getloadavg(),
                           "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "")},
               "descriptor_model": backend.model_id, "signature_conf": asdict(conf),
               "vocabulary_k": vocabulary.k, "queries": len(queries), "repeats": args.repeats, "sizes": {}}
    for size in args.sizes:
        store, identifier = build_database(work, size, enrolled, backend, conf, vocabulary, args.rebuild)
        samples: dict[str, list[float]] = {s: [] for s in STAGES}
        cpu_ms: list[float] = []
        geo_totals: list[float] = []
        correct = 0
        payloads = [q.path.read_bytes() for q in queries]
        for payload in payloads[:2]:  # warm-up: page cache, BLAS threads
            identifier.identify(payload, log=False)
        for repeat in range(args.repeats):
            for query, payload in zip(queries, payloads):
                cpu = time.process_time()
                result = identifier.identify(payload, log=False)
                cpu_ms.append((time.process_time() - cpu) * 1e3)
                for stage in STAGES:
                    samples[stage].append(result.timings_ms.get(stage, 0.0))
                if repeat == 0:
                    correct += int(result.best is not None and result.best.tree_ref == query.tree_ref)
        for payload in payloads[: max(2, len(payloads) // 2)]:
            result = identifier.identify(payload, log=False, lat=46.5, lon=-71.5, radius_km=30.0)
            geo_totals.append(result.timings_ms["total"])
        stages = {s: dict(zip(("p50_ms", "p95_ms"), percentiles(v))) for s, v in samples.items()}
        p50 = stages["total"]["p50_ms"]
        results["sizes"][str(size)] = {
            "enrolled_images": identifier.index.ntotal, "index_kind": identifier.index.kind,
            "candidates": identifier.candidates, "stages": stages,
            "rank1_correct": f"{correct}/{len(queries)}",
            "cpu_per_query_ms": dict(zip(("p50_ms", "p95_ms"), percentiles(cpu_ms))),
            "geo_total_p50_ms": percentiles(geo_totals)[0],
            "speed_up_vs_thesis": THESIS_SECONDS_PER_QUERY * 1000.0 / p50,
            "load_average_after": os.getloadavg(),
        }
        store.dispose()
    return results


def print_table(results: dict) -> None:
    print(f"\nidentify latency, {results['descriptor_model']}, k={results['vocabulary_k']}, "
          f"{results['queries']} queries × {results['repeats']}, {results['machine']['cpus']} CPUs, "
          f"load average at start {results['machine']['load_average_start'][0]:.1f}")
    sizes = list(results["sizes"])
    print("| stage | " + " | ".join(f"{s} p50 / p95 (ms)" for s in sizes) + " |")
    print("|---|" + "---|" * len(sizes))
    for stage in STAGES:
        cells = [f"{results['sizes'][s]['stages'][stage]['p50_ms']:.1f} / "
                 f"{results['sizes'][s]['stages'][stage]['p95_ms']:.1f}" for s in sizes]
        print(f"| {stage} | " + " | ".join(cells) + " |")
    for s in sizes:
        r = results["sizes"][s]
        print(f"{s}: CPU time per query (all threads) p50 {r['cpu_per_query_ms']['p50_ms']:.1f} ms, "
              f"p95 {r['cpu_per_query_ms']['p95_ms']:.1f} ms")
        print(f"{s}: index {r['index_kind']} of {r['enrolled_images']}, rank-1 {r['rank1_correct']}, "
              f"with lat/lon (30 km) p50 {r['geo_total_p50_ms']:.1f} ms, thesis 35.9 s / p50 = "
              f"{r['speed_up_vs_thesis']:.0f}×, load average after {r['load_average_after'][0]:.1f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument("--queries", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--trees", type=int, default=3, help="synthetic trees rendered (2 surfaces each)")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--k", type=int, default=1000, help="vocabulary size (thesis: 1000)")
    parser.add_argument("--descriptor", default="auto")
    parser.add_argument("--precision", default="int8")
    parser.add_argument("--work-dir", default="/tmp/barkid-bench")
    parser.add_argument("--rebuild", action="store_true", help="rebuild the databases")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args(argv)
    if any(s < 1 for s in args.sizes) or args.queries < 1 or args.repeats < 1:
        parser.error("sizes, --queries and --repeats must be positive")
    started = time.perf_counter()
    results = run(args)
    results["wall_seconds"] = time.perf_counter() - started
    print_table(results)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
