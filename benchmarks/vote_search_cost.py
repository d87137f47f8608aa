"""What one vote search costs at registry size: time per query, index bytes and process memory,
for the served IVF-PQ32 vote index and for PQ16. **Cost only, never accuracy** when the gallery
holds copies (`benchmarks/grow_copies.py`): twins of every descriptor break LNBNN's statistics.

    .venv/bin/python benchmarks/vote_search_cost.py --data W/data --queries Q.npz [--variants pq32,pq16]
                     [--threads 1] [--adds 0] [--limit N] [--nprobes 16,8] [--query-descriptors all,300]
                     [--quantizers hnsw,flat] [--build-dir DIR] [--out FILE]

W/data is a service data dir (`benchmarks/replicas.py --grow-to`); Q.npz the cached query
descriptors of `benchmarks/vote_recall.py` (its `sift` entry: one (n, 128) array a query, the
test surfaces' side-lit photos described as the service describes a query). Each variant runs in
a process of its own, so that its memory is its index's: ``pq32`` loads the vote index the
service saved beside the database; another ``pq<m>`` is built from the database in the process
(`vote_index.rebuild_from_database`, the same lists and training, or in a gallery of copies
`grow_copies.build_votes`, which assigns each source photo once; not saved, to keep the disk).
Every query is one `VoteIndex.search(descriptors, 200)`, as the served
pre-filter calls it, on `--threads` FAISS threads. One line per variant:
`vote_search photos=N index=V nlist=L nprobe=P bytes_per_descriptor=B index_mb=S p50_ms=.. p95_ms=..
rss_mb=M load_s=T`, with the CPU, its ISA flags and the load average. `--adds N` then adds N
photos (the query descriptors under new ids) and prints the CPU of the first N/2 adds after the
load against the next: what a catch-up's add costs in a process that has just loaded its index.

Lists at scale: ``rule`` is the index a rebuild makes now (`VoteIndex.nlist_for`: 4·√n lists,
TRAIN_PER_LIST training descriptors a list, HNSW coarse quantizer from HNSW_LISTS lists) in the
served RootSIFT space; ``l<N>`` the same with N lists. They are built once (`build_votes`) and
saved in --build-dir, then loaded by later runs. Within a variant's process every combination of
--nprobes, --query-descriptors (the query's strongest N; ``all``) and, for an HNSW-quantised
index, --quantizers (``flat``: the same centroids searched exactly) is timed on the first --limit
queries, one line each: `vote_search_sweep index=V nprobe=P query_descriptors=Q quantizer=C
p50_ms=.. p95_ms=.. ratio_p50=..` (the ratio to the first line of the run).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import faiss
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.grow_copies import PLAN, build_votes  # noqa: E402
from benchmarks.registry import machine  # noqa: E402
from benchmarks.replicas import memory_mb, served  # noqa: E402
from indexer.store.database import Store  # noqa: E402
from indexer.store.vote_index import HNSW_EF_SEARCH, TRAIN_PER_LIST, VoteIndex, rebuild_from_database  # noqa: E402

CANDIDATES = 200  # photos the pre-filter hands to GV


def variant_index(data: Path, variant: str, build_dir: Path | None = None) -> tuple[VoteIndex, float | None]:
    """The variant's index and the seconds a build from the database took (None: loaded)."""
    store = Store(data_dir=data, upgrade=False)
    try:
        if variant == "pq32":
            return VoteIndex.load(store.votes_path), None
        if variant == "rule" or variant.startswith("l"):
            return lists_index(store, variant, build_dir)
        started = time.perf_counter()
        if (store.data_dir / PLAN).exists():  # a gallery of copies: each source assigned once
            index = build_votes(store, served(store)[0], pq_m=int(variant[2:]))
        else:
            index = rebuild_from_database(VoteIndex(128, pq_m=int(variant[2:])), store, served(store)[0])
        return index, time.perf_counter() - started
    finally:
        store.dispose()


def lists_index(store: Store, variant: str, build_dir: Path | None) -> tuple[VoteIndex, float | None]:
    """``rule`` / ``l<N>``: PQ32 in RootSIFT space with the rule's lists (or N), built from the
    copies once and saved in `build_dir` (then loaded)."""
    saved = build_dir / f"votes-{variant}.faiss" if build_dir else None
    if saved is not None and saved.exists():
        return VoteIndex.load(saved, space="rootsift"), None
    started = time.perf_counter()
    settings = {"space": "rootsift"}
    if variant != "rule":
        lists = int(variant[1:])
        settings |= {"train_vectors": lists * TRAIN_PER_LIST, "train_vectors_max": lists * TRAIN_PER_LIST}
    index = build_votes(store, served(store)[0], nlist=None if variant == "rule" else lists, **settings)
    built = time.perf_counter() - started
    if saved is not None:
        index.save(saved)
    return index, built


def exact_quantizer(index: VoteIndex) -> faiss.Index:
    """A flat quantizer of the same list centroids as the index's HNSW one."""
    hnsw = faiss.downcast_index(faiss.extract_index_ivf(index._index).quantizer)
    flat = faiss.IndexFlatL2(index.dim)
    flat.add(hnsw.storage.reconstruct_n(0, hnsw.ntotal))
    return flat


def timed(index: VoteIndex, descriptors: list[np.ndarray]) -> list[float]:
    times = []
    for d in descriptors:
        t = time.perf_counter()
        index.search(np.asarray(d, np.float32), CANDIDATES)
        times.append((time.perf_counter() - t) * 1000)
    return times


def sweep(index: VoteIndex, descriptors: list[np.ndarray], nprobes: list[int], caps: list[int | None],
          quantizers: list[str]) -> list[dict]:
    """p50 / p95 ms of every (nprobe, query descriptors, quantizer) on the same queries."""
    ivf = faiss.extract_index_ivf(index._index)
    own, rows = ivf.quantizer, []
    kinds = quantizers if index.quantizer == "hnsw" else [index.quantizer]
    for kind in kinds:
        if kind != index.quantizer:
            ivf.quantizer = exact_quantizer(index)
        for nprobe in nprobes:
            ivf.nprobe = nprobe
            if index.quantizer == "hnsw":
                faiss.downcast_index(own).hnsw.efSearch = max(HNSW_EF_SEARCH, nprobe)
            for cap in caps:
                index.query_descriptors = cap
                times = timed(index, descriptors)
                rows.append({"nprobe": nprobe, "query_descriptors": cap or "all", "quantizer": kind,
                             "p50_ms": float(np.percentile(times, 50)), "p95_ms": float(np.percentile(times, 95))})
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
        ivf.quantizer = own
    index.query_descriptors, ivf.nprobe = None, index.nprobe
    return rows


def add_cost(index: VoteIndex, descriptors: list[np.ndarray], adds: int) -> list[float]:
    """CPU ms of each of `adds` photos added after the searches (a catch-up's add; the query
    descriptors as the photos, under ids the index does not hold)."""
    top, out = max(index.image_ids()) + 1, []
    for n in range(adds):
        started = time.process_time()
        index.add(top + n, np.asarray(descriptors[n % len(descriptors)], np.float32))
        out.append((time.process_time() - started) * 1000)
    return out


def measure(data: Path, queries: Path, variant: str, threads: int, adds: int = 0, options: dict | None = None) -> dict:
    """Load (or build) one variant and time every query's search; in its own process."""
    options = options or {}
    faiss.omp_set_num_threads(threads)
    started = time.perf_counter()
    index, built_s = variant_index(data, variant, options.get("build_dir"))
    load_s = time.perf_counter() - started
    loaded = memory_mb()
    descriptors = list(np.load(queries, allow_pickle=True)["sift"])[:options.get("limit")]
    load = os.getloadavg()[0]
    times = timed(index, descriptors)
    after, photos, held = memory_mb(), len(index.image_ids()), index.ntotal
    swept = sweep(index, descriptors, options["nprobes"], options["caps"], options["quantizers"]) \
        if options.get("nprobes") else []
    added = add_cost(index, descriptors, adds)
    size = len(faiss.serialize_index(index._index))  # what its file holds (the photo list apart)
    return {"variant": variant, "photos": photos, "descriptors": held, "kind": index.kind,
            "nlist": index.nlist, "nprobe": index.nprobe, "pq_m": index.pq_m, "threads": threads,
            "quantizer": index.quantizer, "space": index.space, "sweep": swept,
            "bytes_per_descriptor": index.pq_m + 8, "index_mb": round(size / 2**20, 1),
            "queries": len(times), "query_descriptors_mean": float(np.mean([len(d) for d in descriptors])),
            "p50_ms": float(np.percentile(times, 50)), "p95_ms": float(np.percentile(times, 95)),
            "mean_ms": float(np.mean(times)), "load_s": round(load_s, 1), "built_s": built_s,
            "rss_after_load_mb": loaded["rss_mb"], **after, "load_average": [load, os.getloadavg()[0]],
            "add_cpu_ms": added}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--queries", type=Path, required=True)
    parser.add_argument("--variants", default="pq32,pq16")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--adds", type=int, default=0, help="then add N photos, CPU ms each (after a load)")
    parser.add_argument("--limit", type=int, default=None, help="time the first N queries")
    parser.add_argument("--nprobes", default="", help="then sweep these nprobes (e.g. 16,8)")
    parser.add_argument("--query-descriptors", default="all", help="… and these strongest-N caps (all, 300)")
    parser.add_argument("--quantizers", default="hnsw,flat", help="… and, for an HNSW-quantised index, these")
    parser.add_argument("--build-dir", type=Path, default=None, help="rule / l<N> indexes saved and loaded here")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    options = {"limit": args.limit, "build_dir": args.build_dir, "quantizers": args.quantizers.split(","),
               "nprobes": [int(p) for p in args.nprobes.split(",") if p],
               "caps": [None if c == "all" else int(c) for c in args.query_descriptors.split(",")]}
    if args.one:
        print(json.dumps(measure(args.data, args.queries, args.one, args.threads, args.adds, options)), flush=True)
        return
    print(json.dumps(machine()), flush=True)
    rows, first = [], None
    for variant in args.variants.split(","):
        passed = sys.argv[1:]
        out = subprocess.run([sys.executable, __file__, *passed, "--one", variant],
                             cwd=ROOT, check=True,
                             stdout=subprocess.PIPE, text=True).stdout
        rows.append(r := json.loads(out.strip().splitlines()[-1]))
        print(f"vote_search photos={r['photos']} index={variant} nlist={r['nlist']} nprobe={r['nprobe']} "
              f"bytes_per_descriptor={r['bytes_per_descriptor']} index_mb={r['index_mb']} p50_ms={r['p50_ms']:.0f} "
              f"p95_ms={r['p95_ms']:.0f} rss_mb={r['rss_mb']:.0f} load_s={r['load_s']} "
              f"load_average={r['load_average'][0]:.1f}-{r['load_average'][1]:.1f}", flush=True)
        for swept in r["sweep"]:
            first = first or swept["p50_ms"]
            print(f"vote_search_sweep index={variant} nlist={r['nlist']} nprobe={swept['nprobe']} "
                  f"query_descriptors={swept['query_descriptors']} quantizer={swept['quantizer']} "
                  f"p50_ms={swept['p50_ms']:.0f} p95_ms={swept['p95_ms']:.0f} ratio_p50={swept['p50_ms'] / first:.3f}",
                  flush=True)
        if r["add_cpu_ms"]:
            half = len(r["add_cpu_ms"]) // 2
            print(f"vote_add index={variant} first_{half}_cpu_ms={np.mean(r['add_cpu_ms'][:half]):.1f} "
                  f"next_cpu_ms={np.mean(r['add_cpu_ms'][half:]):.1f}", flush=True)
    if args.out:
        args.out.write_text(json.dumps({"machine": machine(), "command": " ".join(sys.argv), "copies": True,
                                        "note": "copies: cost only, not accuracy", "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
