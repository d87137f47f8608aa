"""BoW pre-filter index types: CPU ms per search, recall@200 against exact, build time, bytes per vector.

    .venv/bin/python benchmarks/bow_index_choice.py DB_FOLDER [--queries 60] [--k 200]
        [--candidates flat sq8 sqfp16 pqfs ivf hnsw] [--pq-m 200 250] [--k-factor 4 8 16]
        [--refine RFlat 'Refine(SQfp16)']
        [--vectors N] [--service [--allowed-shares 0.01 0.1 0.5 1]] [--out results.json]

DB_FOLDER is one built by `benchmarks/identify.py` (``<work-dir>/db-<size>-<model>``). The queries
are the BoW vectors of its real photos (not the filler); truth is the exact top k of a flat inner
product index.

With ``--vectors N`` the database's vectors are not searched: the index holds N vectors, the real
photos' vectors of DB_FOLDER plus filler generated as `benchmarks/identify.py` generates it
(`synthetic_bows`, one generator per chunk of `FILLER_CHUNK` seeded ``[N, start]``: at N = the
size of a database built by identify.py these are that database's filler vectors). That measures
10⁶ vectors without a 90 GiB database.

Candidates (FAISS, inner product, one thread): ``flat`` (exact, the truth), ``sq8`` / ``sqfp16``
(`IndexScalarQuantizer` flat: every vector in 8-bit or float16), ``pqfs`` (PQ fast-scan, m
sub-quantisers of 4 bits, with exact refinement of k·k_factor candidates: ``PQ{m}x4fs,RFlat``
and ``PQ{m}x4fs,Refine(SQfp16)``), ``ivf`` (nlist = √n, the service's IVF, several nprobe) and
``hnsw`` (M 32, efConstruction 80, several efSearch; its build is 18 s per 10⁴ vectors on two
loaded cores). Times are CPU ms of the searching thread, so that a shared machine's waiting is
not counted; build times are wall and CPU seconds; bytes per vector is the serialised index's
size over n. ``--service`` adds the service's own `BowIndex` (the kind its size gets), with the
seconds of its rebuild, one removal, one add, save and load, and its searches restricted by
``allowed_ids`` to a random share of the ids (``--allowed-shares``) against a flat `BowIndex`
given the same ids. Besides recall@k, ``real_recall``
is the share of the real photos in the exact top k that the index also returns (the candidates
that can become a match).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import faiss  # noqa: E402

from benchmarks.identify import FILLER_CHUNK, FILLER_PREFIX, synthetic_bows  # noqa: E402

CANDIDATES = ("flat", "sq8", "sqfp16", "pqfs", "ivf", "hnsw")


def cpu_ms_and_ids(index: faiss.Index, queries: np.ndarray, k: int) -> tuple[list[float], list[set[int]]]:
    times, found = [], []
    for q in queries:
        t = time.thread_time()
        _, ids = index.search(q.reshape(1, -1), k)
        times.append((time.thread_time() - t) * 1e3)
        found.append(set(int(i) for i in ids[0] if i >= 0))
    return times, found


def serialised_bytes(index: faiss.Index) -> int:
    """Size of the index as `faiss.write_index` writes it, counted without holding a copy."""
    count = [0]

    def take(chunk: bytes) -> int:
        count[0] += len(chunk)
        return len(chunk)

    writer = faiss.PyCallbackIOWriter(take)
    faiss.write_index(index, writer)
    del writer
    return count[0]


def database_vectors(db_folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids (n,), l2-normalised vectors (n, k), is-real (n,) bool) of a benchmark database."""
    from sqlalchemy import select

    from indexer.store.bow_index import l2_normalise
    from indexer.store.database import Store
    from indexer.store.schema import ImageRecord, SignatureBow, SignatureRecord

    store = Store(f"sqlite:///{db_folder / 'barkid.sqlite'}", db_folder, upgrade=False)
    with store.sessionmaker() as session:
        rows = session.execute(select(SignatureRecord.image_id, SignatureBow.bow, ImageRecord.sha256)
                               .join(ImageRecord, ImageRecord.id == SignatureRecord.image_id)
                               .join(SignatureBow, SignatureBow.signature_id == SignatureRecord.id)).all()
    store.dispose()
    ids = np.fromiter((r[0] for r in rows), np.int64, len(rows))
    vectors = l2_normalise(np.stack([np.frombuffer(r[1], "<f4") for r in rows]))
    real = np.array([not r[2].startswith(FILLER_PREFIX) for r in rows])
    return ids, vectors, real


def filler_database(real_vectors: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids, vectors (n, k), is-real) of n vectors: the real ones first, then identify.py's filler."""
    k = real_vectors.shape[1]
    vectors = np.empty((n, k), np.float32)
    vectors[: len(real_vectors)] = real_vectors
    n_filler = n - len(real_vectors)
    started = time.perf_counter()
    for start in range(0, n_filler, FILLER_CHUNK):
        count = min(FILLER_CHUNK, n_filler - start)
        rng = np.random.default_rng([n, start])
        vectors[len(real_vectors) + start: len(real_vectors) + start + count] = synthetic_bows(rng, count, k)
        if start and start % 100_000 == 0:
            print(f"  filler {start} / {n_filler} ({time.perf_counter() - started:.0f} s)", flush=True)
    real = np.zeros(n, bool)
    real[: len(real_vectors)] = True
    return np.arange(1, n + 1, dtype=np.int64), vectors, real


class Bench:
    """Builds each candidate on the same vectors and measures it against the exact top k."""

    def __init__(self, ids: np.ndarray, vectors: np.ndarray, real: np.ndarray, queries: np.ndarray, k: int):
        self.ids, self.vectors, self.queries, self.k = ids, vectors, queries, k
        self.real_ids = set(int(i) for i in ids[real])
        self.results: dict = {}
        self.truth: list[set[int]] = []

    def build(self, factory: str, train: bool = True, setup=None) -> tuple[faiss.Index, dict]:
        n, dim = self.vectors.shape
        wall, cpu = time.perf_counter(), time.process_time()
        index = faiss.index_factory(dim, factory, faiss.METRIC_INNER_PRODUCT)
        if setup is not None:
            setup(index)
        if train and not index.is_trained:
            index.train(self.vectors)
        mapped = faiss.IndexIDMap2(index)
        mapped.add_with_ids(self.vectors, self.ids)
        built = {"build_s": time.perf_counter() - wall, "build_cpu_s": time.process_time() - cpu,
                 "bytes_per_vector": serialised_bytes(mapped) / n}
        return mapped, built

    def measure(self, name: str, index: faiss.Index, built: dict, **extra) -> None:
        times, found = cpu_ms_and_ids(index, self.queries, self.k)
        if not self.truth:
            self.truth = found
        recall = [len(f & t) / max(1, len(t)) for f, t in zip(found, self.truth)]
        real = [(len(f & t & self.real_ids), len(t & self.real_ids)) for f, t in zip(found, self.truth)]
        r = {"cpu_p50_ms": float(np.percentile(times, 50)), "cpu_p95_ms": float(np.percentile(times, 95)),
             "recall": float(np.mean(recall)), "recall_min": float(np.min(recall)),
             "real_recall": sum(a for a, _ in real) / max(1, sum(b for _, b in real)), **built, **extra}
        self.results[name] = r
        print(f"{name:40s} CPU p50 {r['cpu_p50_ms']:7.2f} ms  p95 {r['cpu_p95_ms']:7.2f} ms  "
              f"recall@{self.k} {r['recall']:.3f} (min {r['recall_min']:.3f}, real {r['real_recall']:.3f})  "
              f"build {r['build_s']:.1f} s ({r['build_cpu_s']:.1f} CPU s)  {r['bytes_per_vector']:.0f} B/vector",
              flush=True)


def run_candidates(bench: Bench, args: argparse.Namespace) -> None:
    n = len(bench.ids)
    flat, built = bench.build("Flat")
    bench.measure("flat", flat, built)
    del flat
    if "sq8" in args.candidates:
        index, built = bench.build("SQ8")
        bench.measure("flat sq8", index, built)
        del index
    if "sqfp16" in args.candidates:
        index, built = bench.build("SQfp16")
        bench.measure("flat sqfp16", index, built)
        del index
    if "pqfs" in args.candidates:
        for m in args.pq_m:
            for refine in args.refine:
                index, built = bench.build(f"PQ{m}x4fs,{refine}")
                refined = faiss.downcast_index(index.index)
                for k_factor in args.k_factor:
                    refined.k_factor = float(k_factor)
                    bench.measure(f"PQ{m}x4fs,{refine} k_factor={k_factor}", index, built,
                                  pq_m=m, k_factor=k_factor, refine=refine)
                del index, refined
    if "ivf" in args.candidates:
        nlist = max(1, int(round(math.sqrt(n))))
        index, built = bench.build(f"IVF{nlist},Flat")
        ivf = faiss.extract_index_ivf(index)
        for nprobe in args.nprobe:
            if nprobe <= nlist:
                ivf.nprobe = nprobe
                bench.measure(f"ivf nlist={nlist} nprobe={nprobe}", index, built, nlist=nlist, nprobe=nprobe)
        del index, ivf
    if "hnsw" in args.candidates:
        def construction(index):
            index.hnsw.efConstruction = args.ef_construction

        index, built = bench.build(f"HNSW{args.hnsw_m},Flat", setup=construction)
        hnsw = faiss.downcast_index(index.index)
        for ef in args.ef_search:
            hnsw.hnsw.efSearch = ef
            bench.measure(f"hnsw M={args.hnsw_m} efSearch={ef}", index, built, M=args.hnsw_m, efSearch=ef,
                          efConstruction=args.ef_construction)
        del index, hnsw


def measure_service_index(bench: Bench, folder: Path, shares: list[float]) -> None:
    """The service's `BowIndex` at this size (its kind by size): rebuild, search CPU ms and
    recall, one removal, one add, save and load (the durable write, checksum on load), and
    searches restricted to a share of the ids (`measure_filtered`)."""
    from indexer.store.bow_index import BowIndex

    n, dim = bench.vectors.shape
    index = BowIndex(dim)
    wall, cpu = time.perf_counter(), time.process_time()
    index.rebuild(bench.ids, bench.vectors)
    built = {"build_s": time.perf_counter() - wall, "build_cpu_s": time.process_time() - cpu}

    class Searcher:  # BowIndex.search behind the faiss-like call cpu_ms_and_ids makes
        def search(self, q, k):
            found = index.search(q, k)
            return found.similarities[None], found.ids[None]

    ops = {}
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        t = time.perf_counter()
        index.save(Path(tmp) / "bow.faiss")
        ops["save_s"] = time.perf_counter() - t
        built["bytes_per_vector"] = (Path(tmp) / "bow.faiss").stat().st_size / n
        t = time.perf_counter()
        BowIndex.load(Path(tmp) / "bow.faiss")
        ops["load_s"] = time.perf_counter() - t
    victim = int(bench.ids[-1])
    t = time.perf_counter()
    index.remove([victim])
    ops["remove_one_s"] = time.perf_counter() - t
    t = time.perf_counter()
    index.add([victim], bench.vectors[-1:])
    ops["add_one_s"] = time.perf_counter() - t
    bench.measure(f"service BowIndex ({index.kind} {json.dumps(index.parameters())})", Searcher(), built,
                  kind=index.kind, **index.parameters(), **ops)
    print("  " + ", ".join(f"{key} {value:.2f}" for key, value in ops.items()), flush=True)
    if shares:
        exact = BowIndex(dim, fast_threshold=n + 1, ivf_threshold=n + 1)
        exact.rebuild(bench.ids, bench.vectors)
        measure_filtered(bench, index, exact, shares)


def measure_filtered(bench: Bench, index, exact, shares: list[float]) -> None:
    """`index.search` with `allowed_ids` (a geographic filter): a random `share` of the ids plus
    the real photos, against `exact` (a flat `BowIndex`) with the same ids: CPU ms, recall@k."""
    rng = np.random.default_rng(0)
    real = np.array(sorted(bench.real_ids), np.int64)
    for share in shares:
        allowed = np.union1d(rng.choice(bench.ids, int(share * len(bench.ids)), replace=False), real)
        rows = {}
        for name, searched in (("exact", exact), (index.kind, index)):
            times, found = [], []
            for q in bench.queries:
                t = time.thread_time()
                result = searched.search(q, bench.k, allowed_ids=allowed)
                times.append((time.thread_time() - t) * 1e3)
                found.append(set(result.ids.tolist()))
            rows[name] = (times, found)
        truth = rows["exact"][1]
        for name, (times, found) in rows.items():
            recall = float(np.mean([len(f & t) / max(1, len(t)) for f, t in zip(found, truth)]))
            r = {"cpu_p50_ms": float(np.percentile(times, 50)), "cpu_p95_ms": float(np.percentile(times, 95)),
                 "recall": recall, "allowed": len(allowed)}
            bench.results[f"service {name} allowed {share:g}"] = r
            print(f"service {name:6s} allowed {len(allowed):7d} ({share:.0%}): CPU p50 {r['cpu_p50_ms']:7.2f} ms  "
                  f"p95 {r['cpu_p95_ms']:7.2f} ms  recall@{bench.k} {recall:.3f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("db_folder", type=Path)
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--k", type=int, default=200)
    parser.add_argument("--vectors", type=int, help="index this many vectors: the real ones plus identify.py filler")
    parser.add_argument("--candidates", nargs="+", choices=CANDIDATES, default=["flat", "sq8", "sqfp16", "pqfs", "ivf"])
    parser.add_argument("--pq-m", type=int, nargs="+", default=[200, 250],
                        help="PQ sub-quantisers (divide the dimension)")
    parser.add_argument("--k-factor", type=int, nargs="+", default=[4, 8, 16], help="refined candidates / k")
    parser.add_argument("--refine", nargs="+", default=["RFlat", "Refine(SQfp16)"],
                        help="FAISS refinement stages after the PQ fast-scan")
    parser.add_argument("--nprobe", type=int, nargs="+", default=[16, 64, 128])
    parser.add_argument("--hnsw-m", type=int, default=32)
    parser.add_argument("--ef-construction", type=int, default=80)
    parser.add_argument("--ef-search", type=int, nargs="+", default=[256, 512])
    parser.add_argument("--service", action="store_true",
                        help="also the service's BowIndex: rebuild, search, one removal, one add, save, load")
    parser.add_argument("--allowed-shares", type=float, nargs="*", default=[0.01, 0.1, 0.5, 1.0],
                        help="with --service: searches restricted to this share of the ids (a geo filter)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    faiss.omp_set_num_threads(1)
    ids, vectors, real = database_vectors(args.db_folder)
    queries = vectors[real][: args.queries]
    if args.vectors:
        ids, vectors, real = filler_database(vectors[real], args.vectors)
    n, dim = vectors.shape
    print(f"{n} vectors of {dim} ({int(real.sum())} real), {len(queries)} real queries, k = {args.k}, "
          f"load average {os.getloadavg()[0]:.1f}", flush=True)
    bench = Bench(ids, vectors, real, queries, args.k)
    run_candidates(bench, args)
    if args.service:
        measure_service_index(bench, args.out.parent if args.out else Path(tempfile.gettempdir()),
                              args.allowed_shares)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"n": n, "dim": dim, "queries": len(queries), "k": args.k,
                                        "vectors_only": bool(args.vectors), "faiss": faiss.__version__,
                                        "load_average_end": os.getloadavg(), "indexes": bench.results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
