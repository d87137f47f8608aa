"""BoW pre-filter index types on one database: CPU ms per search and recall@200 against exact.

    .venv/bin/python benchmarks/bow_index_choice.py DB_FOLDER [--queries 60] [--k 200] [--no-hnsw]

DB_FOLDER is one built by `benchmarks/identify.py` (``<work-dir>/db-<size>-<model>``). The queries
are the BoW vectors of its real photos (not the filler); truth is the exact top k of a flat inner
product index. Candidates: the service's `BowIndex` (flat below its IVF threshold, IVF with
nlist = √n above), FAISS IVF at several nprobe, HNSW (inner product) at several efSearch, and
flat on 8-bit scalar-quantised vectors. Times are CPU ms of the searching thread (one FAISS
thread), so that a shared machine's waiting is not counted.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import faiss  # noqa: E402


def cpu_ms_and_ids(index: faiss.Index, queries: np.ndarray, k: int) -> tuple[list[float], list[set[int]]]:
    times, found = [], []
    for q in queries:
        t = time.thread_time()
        _, ids = index.search(q.reshape(1, -1), k)
        times.append((time.thread_time() - t) * 1e3)
        found.append(set(int(i) for i in ids[0] if i >= 0))
    return times, found


def summary(times: list[float], found: list[set[int]], truth: list[set[int]], build_s: float, extra: dict) -> dict:
    recall = float(np.mean([len(f & t) / max(1, len(t)) for f, t in zip(found, truth)]))
    return {"cpu_p50_ms": float(np.percentile(times, 50)), "cpu_p95_ms": float(np.percentile(times, 95)),
            "recall": recall, "build_s": build_s, **extra}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("db_folder", type=Path)
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--k", type=int, default=200)
    parser.add_argument("--no-hnsw", action="store_true", help="leave HNSW out (its build is minutes at 100k)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    from sqlalchemy import select

    from indexer.store.bow_index import l2_normalise
    from indexer.store.database import Store
    from indexer.store.schema import ImageRecord, SignatureRecord

    faiss.omp_set_num_threads(1)
    store = Store(f"sqlite:///{args.db_folder / 'barkid.sqlite'}", args.db_folder, upgrade=False)
    with store.sessionmaker() as session:
        rows = session.execute(select(SignatureRecord.image_id, SignatureRecord.bow, ImageRecord.sha256)
                               .join(ImageRecord, ImageRecord.id == SignatureRecord.image_id)
                               .where(SignatureRecord.bow.is_not(None))).all()
    ids = np.fromiter((r[0] for r in rows), np.int64, len(rows))
    vectors = l2_normalise(np.stack([np.frombuffer(r[1], "<f4") for r in rows]))
    real = np.array([not r[2].startswith("z") for r in rows])
    del rows
    queries = vectors[real][: args.queries]
    n, dim = vectors.shape
    print(f"{n} vectors of {dim}, {len(queries)} real queries, k = {args.k}", flush=True)
    results: dict = {"n": n, "dim": dim, "queries": len(queries), "k": args.k, "indexes": {}}

    flat = faiss.IndexIDMap2(faiss.IndexFlatIP(dim))
    flat.add_with_ids(vectors, ids)
    times, truth = cpu_ms_and_ids(flat, queries, args.k)
    results["indexes"]["flat"] = summary(times, truth, truth, 0.0, {})

    nlist = max(1, int(round(math.sqrt(n))))
    t = time.perf_counter()
    ivf = faiss.IndexIVFFlat(faiss.IndexFlatIP(dim), dim, nlist, faiss.METRIC_INNER_PRODUCT)
    ivf.train(vectors)
    ivf.add_with_ids(vectors, ids)
    build = time.perf_counter() - t
    for nprobe in (16, 32, 64, 128):
        if nprobe > nlist:
            continue
        ivf.nprobe = nprobe
        times, found = cpu_ms_and_ids(ivf, queries, args.k)
        results["indexes"][f"ivf nlist={nlist} nprobe={nprobe}"] = summary(times, found, truth, build, {})
    del ivf

    t = time.perf_counter()
    sq = faiss.IndexIDMap2(faiss.IndexScalarQuantizer(dim, faiss.ScalarQuantizer.QT_8bit, faiss.METRIC_INNER_PRODUCT))
    sq.train(vectors)
    sq.add_with_ids(vectors, ids)
    build = time.perf_counter() - t
    times, found = cpu_ms_and_ids(sq, queries, args.k)
    results["indexes"]["flat sq8"] = summary(times, found, truth, build, {})
    del sq

    for ef in () if args.no_hnsw else (256, 512):
        if ef == 256:
            t = time.perf_counter()
            hnsw = faiss.IndexHNSWFlat(dim, 32, faiss.METRIC_INNER_PRODUCT)
            hnsw.hnsw.efConstruction = 80
            mapped = faiss.IndexIDMap2(hnsw)
            mapped.add_with_ids(vectors, ids)
            build = time.perf_counter() - t
        hnsw.hnsw.efSearch = ef
        times, found = cpu_ms_and_ids(mapped, queries, args.k)
        results["indexes"][f"hnsw M=32 efSearch={ef}"] = summary(times, found, truth, build, {})

    for name, r in results["indexes"].items():
        print(f"{name:32s} CPU p50 {r['cpu_p50_ms']:7.2f} ms  p95 {r['cpu_p95_ms']:7.2f} ms  "
              f"recall@{args.k} {r['recall']:.3f}  build {r['build_s']:.0f} s", flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=2))
    store.dispose()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
