"""Two processes on one database: how soon, and at what CPU cost, one process's index takes in a
photo the other enrolled.

    .venv/bin/python benchmarks/replicas.py --source DATA_DIR --work W [--writes 20] [--modes log,rebuild]
                     [--grow-to N] [--out FILE]

DATA_DIR is a service data dir with an enrolled registry (its `barkid.sqlite`, BoW and vote index
files; e.g. the 10,000-photo one of `benchmarks/registry.py`): it is copied into W once and never
written. `--grow-to N` first grows the copy to N photos with copies of its photos' signature rows
and builds both indexes from it (`benchmarks/grow_copies.py`; resumable): **copies, for cost
figures only, never accuracy**. Then, per mode, a follower process loads the BoW index and the vote index of the served
model as a service does and polls the database generation every 2 ms (what every identify does,
`IndexSync.refresh_if_stale` and `VotePrefilter.refresh`, one FAISS thread); the writer — this process — enrolls
`--writes` photos one at a time: each a new tree and surface holding a copy of an enrolled photo's
real signature rows (SIFT and its companion), committed with its generation bump as enrollment
commits it. The follower reports, per generation, when its indexes held the photo and the CPU time
its catch-up took (`time.process_time`, the follower's own, over both indexes; the BoW index's
share apart), and once its start: the seconds to load both index files and its RSS then.

Modes: `log` — the bump logs the photo added (the index change log: the follower reads that one
photo); `rebuild` — the bump lists nothing, so the follower does what it did before the log: the
BoW index rebuilt from every BoW row, the vote index by the difference of photo sets.

Prints one line per mode `replicas mode=M photos=N catchup_p50_ms=.. catchup_p95_ms=..
cpu_per_write_ms=..` (delay = the follower's caught-up instant − the writer's commit instant, one
clock), the CPU and ISA, and last `replicas photos=N catchup_p95_ms=X cpu_per_write_ms=Y` of the
log mode.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import faiss
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.grow_copies import build_indexes, grow  # noqa: E402
from benchmarks.registry import machine  # noqa: E402
from indexer.serving.index_sync import IndexSync  # noqa: E402
from indexer.serving.prefilter import VotePrefilter  # noqa: E402
from indexer.store.bow_index import ensure_consistent  # noqa: E402
from indexer.store.database import SETTING_VOCABULARY, Store  # noqa: E402
from indexer.store.schema import ImageRecord, Setting, SignatureBow, SignatureRecord, Surface, Tree  # noqa: E402

FILES = ("barkid.sqlite", "barkid.bow.faiss", "barkid.bow.faiss.json", "barkid.votes.faiss",
         "barkid.votes.faiss.json", "barkid.votes.faiss.photos.npz")
POLL_S = 0.002


def prepare(source: Path, work: Path) -> Path:
    """W/data: a copy of the source data dir's database and index files (made once)."""
    data = work / "data"
    if not (data / "barkid.sqlite").exists():
        data.mkdir(parents=True, exist_ok=True)
        for name in FILES:
            if (source / name).exists():
                shutil.copy2(source / name, data / name)
        for name in ("vocabularies",):
            if (source / name).is_dir():
                shutil.copytree(source / name, data / name, dirs_exist_ok=True)
    Store(data_dir=data).dispose()  # migrate the copy to head
    return data


def served(store: Store) -> tuple[str, str, int]:
    """(descriptor model, vocabulary version, k) of the registry's BoW."""
    with store.sessionmaker() as session:
        key, vocabulary = session.query(Setting.key, Setting.value).filter(
            Setting.key.like(f"{SETTING_VOCABULARY}:%")).order_by(Setting.key).first()
        model = key.split(":", 1)[1]
        row = session.query(SignatureBow.bow).join(SignatureRecord, SignatureRecord.id == SignatureBow.signature_id
                                                   ).filter(SignatureRecord.descriptor_model == model).first()
    return model, vocabulary, len(row[0]) // 4


def follow(data: Path, profile: Path | None = None) -> None:
    """The follower: load both indexes, then poll and catch up, one JSON line per generation.
    One FAISS thread, as the service runs (`Identifier(faiss_threads=1)`)."""
    started = time.perf_counter()
    faiss.omp_set_num_threads(1)
    store = Store(data_dir=data, upgrade=False)
    model, vocabulary, k = served(store)
    index, _ = ensure_consistent(store, k, descriptor_model=model, vocabulary_version=vocabulary)
    sync = IndexSync(store, index, dim=k, descriptor_model=model, vocabulary_version=vocabulary,
                     ivf_threshold=index.ivf_threshold)
    votes = VotePrefilter(store, model, 128)
    print(json.dumps({"ready": True, "generation": index.generation, "photos": index.ntotal,
                      "load_s": time.perf_counter() - started, **memory_mb()}), flush=True)
    seen = index.generation
    while True:
        if store.index_generation() == seen:
            time.sleep(POLL_S)
            continue
        profiler = cProfile.Profile() if profile else None
        if profiler:
            profiler.enable()
        cpu = time.process_time()
        sync.refresh_if_stale()
        bow = time.process_time()
        votes.refresh()
        bow, cpu = bow - cpu, time.process_time() - cpu
        if profiler:
            profiler.disable()
            profiler.dump_stats(profile.with_name(f"{profile.name}.{sync.index.generation}"))
        seen = sync.index.generation
        print(json.dumps({"generation": seen, "at": time.time(), "cpu_ms": cpu * 1000, "bow_cpu_ms": bow * 1000,
                          "photos": sync.index.ntotal, "votes_photos": len(votes.index.image_ids())}), flush=True)


def memory_mb() -> dict:
    """The process's resident memory now and at its peak (MB), from /proc/self/status."""
    fields = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
    return {name: round(int(fields[key].split()[0]) / 1024, 1) for name, key in (("rss_mb", "VmRSS"),
                                                                                 ("peak_rss_mb", "VmHWM"))}


def enroll_copy(store: Store, source_image: int, tag: str, log: bool) -> tuple[int, float]:
    """A new tree + surface + image carrying a copy of `source_image`'s signature rows, committed
    with its generation bump; (generation, commit instant)."""
    with store.session() as session:
        image = session.get(ImageRecord, source_image)
        tree = Tree(external_ref=f"REPLICA-{tag}")
        session.add(tree)
        session.flush()
        surface = Surface(tree_id=tree.id, label=f"REPLICA-{tag}_frame-1")
        session.add(surface)
        session.flush()
        copy = ImageRecord(surface_id=surface.id, sha256=image.sha256, file_name=image.file_name, path=image.path,
                           width=image.width, height=image.height, bytes=image.bytes)
        session.add(copy)
        session.flush()
        for row in session.query(SignatureRecord).filter(SignatureRecord.image_id == source_image).all():
            session.add(SignatureRecord(**{c: getattr(row, c) for c in (
                "descriptor_model", "vocabulary_version", "n", "keypoints", "descriptor_rows", "descriptor_cols",
                "descriptor_dtype", "descriptors", "bow", "neighbours_alpha", "neighbours")}, image_id=copy.id))
        store.index_generation(session)
        generation = store.bump_index_generation(session, added=[copy.id] if log else ())
    return generation, time.time()


def run_mode(data: Path, mode: str, writes: int, seed: int, profile: Path | None = None) -> dict:
    load = os.getloadavg()[0]
    follower = subprocess.Popen([sys.executable, __file__, "--follow", str(data)]
                                + (["--profile", str(profile)] if profile else []), stdout=subprocess.PIPE,
                                text=True, cwd=ROOT)
    try:
        first = json.loads(follower.stdout.readline())
        assert first.get("ready"), first
        store = Store(data_dir=data, upgrade=False)
        with store.sessionmaker() as session:
            ids = [i for (i,) in session.query(ImageRecord.id).order_by(ImageRecord.id).all()]
        rng = np.random.default_rng(seed)
        delays, cpu, bow = [], [], []
        for n in range(writes):
            generation, committed = enroll_copy(store, int(rng.choice(ids)), f"{mode}-{time.time_ns()}-{n}", mode == "log")
            while True:
                line = json.loads(follower.stdout.readline())
                if line["generation"] >= generation:
                    break
            delays.append((line["at"] - committed) * 1000)
            cpu.append(line["cpu_ms"])
            bow.append(line["bow_cpu_ms"])
            time.sleep(0.05)
        store.dispose()
    finally:
        follower.kill()
        follower.wait()
    return {"mode": mode, "photos": first["photos"], "writes": writes, "load_average": [load, os.getloadavg()[0]],
            "catchup_p50_ms": float(np.percentile(delays, 50)), "catchup_p95_ms": float(np.percentile(delays, 95)),
            "cpu_per_write_ms": float(np.mean(cpu)), "cpu_p95_ms": float(np.percentile(cpu, 95)),
            "bow_cpu_per_write_ms": float(np.mean(bow)), "follower_load_s": first["load_s"],
            "follower_rss_mb": first["rss_mb"], "follower_peak_rss_mb": first["peak_rss_mb"],
            "delays_ms": delays, "cpu_ms": cpu}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", type=Path)
    parser.add_argument("--work", type=Path)
    parser.add_argument("--writes", type=int, default=20)
    parser.add_argument("--modes", default="log,rebuild")
    parser.add_argument("--out", type=Path, default=None, help="the results as JSON (default W/replicas.json)")
    parser.add_argument("--grow-to", type=int, default=None,
                        help="first grow the copy to N photos with copies of its photos' rows (cost figures only)")
    parser.add_argument("--profile", type=Path, default=None,
                        help="cProfile the follower's catch-ups: one stats file FILE.<generation> a write")
    parser.add_argument("--follow", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.follow is not None:
        follow(args.follow, args.profile)
        return
    data = prepare(args.source, args.work)
    if args.grow_to:
        faiss.omp_set_num_threads(1)  # a shared machine: OpenMP's spinning threads cost more than they give
        store = Store(data_dir=data, upgrade=False)
        grow(store, args.grow_to)
        model, vocabulary, k = served(store)
        build_indexes(store, model, vocabulary, k)
        store.dispose()
    print(json.dumps(machine()))
    results = {}
    for seed, mode in enumerate(m for m in args.modes.split(",") if m):
        results[mode] = result = run_mode(data, mode, args.writes, seed, args.profile)
        print(f"replicas mode={mode} photos={result['photos']} writes={result['writes']} "
              f"catchup_p50_ms={result['catchup_p50_ms']:.1f} catchup_p95_ms={result['catchup_p95_ms']:.1f} "
              f"cpu_per_write_ms={result['cpu_per_write_ms']:.1f} cpu_p95_ms={result['cpu_p95_ms']:.1f} "
              f"bow_cpu_per_write_ms={result['bow_cpu_per_write_ms']:.1f} follower_load_s={result['follower_load_s']:.1f} "
              f"follower_rss_mb={result['follower_rss_mb']:.0f}", flush=True)
    if not results:
        return
    (args.out or args.work / "replicas.json").write_text(json.dumps(
        {"machine": machine(), "command": " ".join(sys.argv[1:]), "results": results}, indent=2))
    if "log" in results and "rebuild" in results:
        print(f"replicas rebuild/log cpu ratio={results['rebuild']['cpu_per_write_ms'] / results['log']['cpu_per_write_ms']:.1f}")
    last = results.get("log") or next(iter(results.values()))
    print(f"replicas photos={last['photos']} catchup_p95_ms={last['catchup_p95_ms']:.1f} "
          f"cpu_per_write_ms={last['cpu_per_write_ms']:.1f}")


if __name__ == "__main__":
    main()
