"""Identification latency per stage at 10k and 100k enrolled photos (1M where the disk allows),
for 12 MP phone photos, against the thesis's 35.9 s, with storage, memory and enrollment rate.

    .venv/bin/python benchmarks/identify.py [--sizes 10000 100000] [--descriptors auto sift]
                                            [--queries 12] [--repeats 2] [--work-dir TMP/barkid-bench]
                                            [--index-compare] [--cold-load] [--patch-rate]
                                            [--query-keypoints 250] [--query-max-side 1000]
                                            [--out results.json]

The database holds the real signatures of a synthetic forest (`indexer.synth`, cropped with its
manifest) plus *filler* images up to the size: synthesised signatures (500 keypoints from a pool
of real layouts, random descriptors of the real ones' width and dtype, random sparse
l2-normalised BoW vectors), so that BoW search, candidate loading and GV cost what they would
with that many photos. Filler is generated vectorised and inserted in bulk, one transaction per
chunk; the database is kept under ``--work-dir`` (one folder per size and descriptor model) and
reused when it holds the size, or completed from where an interrupted build stopped.

Queries are the held-out *uncropped* photos of enrolled surfaces (1600×1200), upscaled to
4000×3000 (12 MP) and JPEG-encoded as a phone does (quality 90, 4:2:0), run through
`Identifier.identify` as the service does (decode → signature → BoW top-200 → GV →
aggregation); each query is checked to find its tree at rank 1. Reported per size: p50 / p95 per
stage (wall ms), CPU time per query (all threads of the process), RSS after the queries and its
peak while they ran, database and index size, bytes per enrolled photo, and the thesis's time per
query (35.896 s: GV on 200 BoW candidates, thesis §3.7) divided by our p50; once per descriptor
the enrollment rate on the real photos (crops, and their 12 MP renderings). For each size one
machine-readable line ``identify photos=N p50_ms=X p95_ms=Y rss_mb=Z descriptor=D``.

``auto`` is the served descriptor (`resolve_descriptors`); when it resolves to SIFT, DeepBark
int8 is measured too (``--descriptors`` default), so that the learned model's cost is on record,
else SIFT. A fusion (``sift+deepbark``) is skipped with the reason: its filler would need the
companion's rows; `benchmarks/fusion_cost.py` measures what it adds to SIFT's time.

Options: ``--index-compare`` times the flat index against the served one (`BowIndex`'s kind
for the size) and IVF at several nprobe on the query BoWs, with their recall@200 against flat; ``--cold-load`` times the candidate load with the
database file evicted from the page cache (``posix_fadvise(DONTNEED)`` on its files) and warm;
``--patch-rate`` prints patches/s of DeepBark and SqueezeBark int8 and descriptors/s of SIFT;
``--query-keypoints`` / ``--query-max-side`` re-run the queries with fewer query keypoints or a
smaller working size (enrolled signatures unchanged), with their rank-1.

The machine's load average and CPU are printed with the results: on a shared machine the wall
figures include waiting for the CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sqlalchemy import func, insert, select  # noqa: E402
from tqdm import tqdm  # noqa: E402

THESIS_SECONDS_PER_QUERY = 35.896  # thesis §3.7: GV on the 200 BoW candidates + BoW preselection
STAGES = ("decode", "signature", "geo_filter", "bow_search", "load", "gv", "aggregate", "total")
QUERY_POSES = ("left_3", "right_3")
PHONE_SIZE = (4000, 3000)  # 12 MP, 4:3 like the synthetic photos (1600×1200)
PHONE_JPEG_QUALITY = 90
FILLER_CHUNK = 1000  # photos per transaction (a multiple of 20: 2 surfaces × 10 photos per tree)
FILLER_PREFIX = "z"  # sha256 of filler images: "z" + 63 hex digits (never a real digest)
DISK_RESERVE_BYTES = 15 * 2**30  # left free on the disk for everyone else
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "amx_int8")


def pose_of(path: Path) -> str:
    return path.stem.split("_", 2)[-1]


def prepare_photos(work: Path, trees: int, seed: int) -> tuple[list, list, Path]:
    """Synthetic forest photos, cropped: (enrolled PhotoItems, held-out query PhotoItems, synth root)."""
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
    return enrolled, queries, synth


def phone_jpeg(source: Path, target: Path, size: tuple[int, int] = PHONE_SIZE,
               quality: int = PHONE_JPEG_QUALITY) -> bytes:
    """The photo at `source` resized (bicubic) to `size` (width, height) and JPEG-encoded at
    `quality` with 4:2:0 chroma (a phone camera's output), cached at `target`."""
    if not target.exists():
        import cv2

        photo = cv2.imread(str(source), cv2.IMREAD_COLOR)
        big = cv2.resize(photo, size, interpolation=cv2.INTER_CUBIC)
        ok, data = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, quality,
                                              cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420])
        if not ok:
            raise RuntimeError(f"cannot encode {source}")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data.tobytes())
    return target.read_bytes()


def phone_queries(queries: list, synth: Path, work: Path) -> list[tuple[object, bytes]]:
    """(item, 12 MP JPEG bytes) of each held-out photo: its uncropped synth photo, rendered."""
    out = []
    for item in queries:
        source = synth / item.path.parent.name / item.path.name
        out.append((item, phone_jpeg(source, work / "phone" / f"{item.path.stem}.jpg")))
    return out


def synthetic_bows(rng: np.random.Generator, n: int, k: int, words: int = 300) -> np.ndarray:
    """(n, k) float32 sparse non-negative l2-normalised vectors (like TF-IDF BoWs of 500
    keypoints): `words` distinct words per row, vectorised (the top `words` of random keys)."""
    words = min(words, k)
    chosen = np.argpartition(rng.random((n, k), dtype=np.float32), k - words, axis=1)[:, k - words:]
    bows = np.zeros((n, k), np.float32)
    np.put_along_axis(bows, chosen, rng.random((n, words), dtype=np.float32) + 0.1, axis=1)
    bows /= np.linalg.norm(bows, axis=1, keepdims=True)
    return bows


def synthetic_descriptors(rng: np.random.Generator, count: int, n: int, cols: int, dtype: str) -> np.ndarray:
    """(count, n, cols) descriptors in the stored dtype: uint8 like SIFT, or float16 like the
    learned models (random bytes through a table of 256 values spread around 0 with about unit
    row norm: GV's cost depends on the shape and dtype, not on the values)."""
    codes = rng.integers(0, 256, (count, n, cols), dtype=np.uint8)
    if dtype == "uint8":
        return codes
    table = ((np.arange(256, dtype=np.float32) - 127.5) / (73.9 * np.sqrt(cols))).astype(np.dtype(dtype).newbyteorder("<"))
    return table[codes]


def _next_id(session, model) -> int:
    return int(session.scalar(select(func.coalesce(func.max(model.id), 0)))) + 1


def add_filler(store, identifier, first: int, n_filler: int, layouts: list[np.ndarray],
               descriptor: tuple[int, str], seed: int) -> None:
    """Insert filler images `first`..`n_filler - 1` (10 per surface, 2 surfaces per tree) in bulk,
    one transaction per FILLER_CHUNK photos (a build interrupted between chunks resumes)."""
    from indexer.core.matching import spatial_neighbours
    from indexer.store.blobs import encode_bow, encode_keypoints, encode_neighbours
    from indexer.store.schema import ImageRecord, SignatureBow, SignatureRecord, Surface, Tree

    cols, dtype = descriptor
    neighbour_pool = [encode_neighbours(spatial_neighbours(kp, identifier.gv_alpha)) for kp in layouts]
    keypoint_pool = [encode_keypoints(kp) for kp in layouts]
    k = identifier.vocabulary.k
    n = len(layouts[0])
    bar = tqdm(total=n_filler, initial=first, desc="filler", unit="photo")
    for start in range(first, n_filler, FILLER_CHUNK):
        rng = np.random.default_rng([seed, start])  # per chunk: a resumed build writes the same rows
        count = min(FILLER_CHUNK, n_filler - start)
        bows = synthetic_bows(rng, count, k)
        descriptors = synthetic_descriptors(rng, count, n, cols, dtype)
        which = rng.integers(len(layouts), size=count)
        t_lo, t_hi = start // 20, (start + count - 1) // 20
        s_lo, s_hi = start // 10, (start + count - 1) // 10
        lat = 46.0 + rng.uniform(0, 1, t_hi - t_lo + 1)
        lon = -72.0 + rng.uniform(0, 1, t_hi - t_lo + 1)
        with store.session() as session:
            tree0, surface0, image0 = _next_id(session, Tree), _next_id(session, Surface), _next_id(session, ImageRecord)
            session.execute(insert(Tree), [
                {"id": tree0 + t - t_lo, "external_ref": f"FILLER-tree-{t}", "latitude": float(lat[t - t_lo]),
                 "longitude": float(lon[t - t_lo])} for t in range(t_lo, t_hi + 1)])
            session.execute(insert(Surface), [
                {"id": surface0 + s - s_lo, "tree_id": tree0 + s // 2 - t_lo, "label": f"FILLER-surface-{s}"}
                for s in range(s_lo, s_hi + 1)])
            session.execute(insert(ImageRecord), [
                {"id": image0 + j, "surface_id": surface0 + (start + j) // 10 - s_lo,
                 "sha256": f"{FILLER_PREFIX}{seed:015x}{start + j:048x}", "width": 1600, "height": 1200,
                 "bytes": 1_800_000} for j in range(count)])
            signature0 = _next_id(session, SignatureRecord)
            session.execute(insert(SignatureRecord), [
                {"id": signature0 + j, "image_id": image0 + j, "descriptor_model": identifier.descriptor_model,
                 "vocabulary_version": identifier.vocabulary_version, "n": n,
                 "keypoints": keypoint_pool[which[j]], "descriptor_rows": n, "descriptor_cols": cols,
                 "descriptor_dtype": dtype, "descriptors": descriptors[j].tobytes(),
                 "neighbours_alpha": identifier.gv_alpha,
                 "neighbours": neighbour_pool[which[j]]} for j in range(count)])
            session.execute(insert(SignatureBow), [{"signature_id": signature0 + j, "bow": encode_bow(bows[j])}
                                                   for j in range(count)])
            store.bump_index_generation(session)
        bar.update(count)
    bar.close()


def _counts(store) -> tuple[int, int]:
    """(images, filler images) in the store."""
    from indexer.store.schema import ImageRecord

    with store.sessionmaker() as session:
        images = session.scalar(select(func.count()).select_from(ImageRecord))
        filler = session.scalar(select(func.count()).select_from(ImageRecord)
                                .where(ImageRecord.sha256.like(f"{FILLER_PREFIX}%")))
    return int(images or 0), int(filler or 0)


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.iterdir() if p.is_file())


def disk_check(work: Path, size: int, bytes_per_photo: float) -> str | None:
    """Why a database of `size` photos cannot be built under `work` (None: it fits)."""
    need = size * bytes_per_photo * 1.1
    free = shutil.disk_usage(work).free
    if need > free - DISK_RESERVE_BYTES:
        return (f"skipped {size} photos: needs ≈ {need / 2**30:.0f} GiB ({bytes_per_photo / 1024:.0f} KiB a photo), "
                f"{free / 2**30:.0f} GiB free of which {DISK_RESERVE_BYTES / 2**30:.0f} GiB stay for others")
    return None


def build_database(work: Path, size: int, enrolled: list, backend, conf, vocabulary_fn, rebuild: bool):
    """A store with the real photos and filler up to `size` images; returns (store, identifier, built).

    Kept under work/db-<size>-<model>; an interrupted build resumes after its last chunk; one
    holding the size is reused."""
    from indexer.pipeline.enroll import enroll_items
    from indexer.serving.identifier import Identifier
    from indexer.serving.vocabularies import save_vocabulary
    from indexer.store.blobs import decode_keypoints
    from indexer.store.database import Store
    from indexer.store.schema import SignatureRecord

    folder = work / f"db-{size}-{backend.model_id.replace(':', '-')}"
    marker = folder / "real-photos-enrolled.json"
    if rebuild:
        shutil.rmtree(folder, ignore_errors=True)
    if folder.exists() and not marker.exists():  # the real enrollment did not finish: start again
        shutil.rmtree(folder)
    store = Store(f"sqlite:///{folder / 'barkid.sqlite'}", folder)
    real = enrolled[: min(len(enrolled), size)]
    if not marker.exists():
        save_vocabulary(store, vocabulary_fn(), signature_conf=conf)
        identifier = Identifier.open(store, backend=backend)
        enroll_items(identifier, real, progress=True)
        write_marker = True
    else:
        have, filler = _counts(store)
        if have == size:
            return store, Identifier.open(store, backend=backend), False
        identifier = Identifier.open(store, backend=backend)
        write_marker = False
    if write_marker:  # the real photos enrolled (some may fail or be duplicates): filler tops up to size
        marker.write_text(json.dumps({"real": _counts(store)[0]}))
    real_images = int(json.loads(marker.read_text())["real"])
    with store.sessionmaker() as session:
        rows = session.execute(select(SignatureRecord.keypoints, SignatureRecord.n, SignatureRecord.descriptor_cols,
                                      SignatureRecord.descriptor_dtype).limit(64)).all()
    layouts = [decode_keypoints(r.keypoints, r.n).copy() for r in rows]
    # filler keypoint layouts: the real ones, topped up to 500 keypoints where they have fewer
    rng = np.random.default_rng(0)
    full = []
    for kp in layouts:
        extra = max(0, 500 - len(kp))
        more = np.c_[rng.uniform(20, 1580, extra), rng.uniform(20, 1180, extra),
                     rng.uniform(3, 20, extra), rng.uniform(0, 360, extra)].astype(np.float32)
        full.append(np.vstack([kp, more])[:500])
    _, filler = _counts(store)
    with identifier.batch():  # the index is rebuilt once, at the end
        add_filler(store, identifier, filler, size - real_images, full, (int(rows[0].descriptor_cols),
                                                                     str(rows[0].descriptor_dtype)), seed=size)
    identifier.ensure_consistent()
    return store, identifier, True


def percentiles(values: list[float]) -> tuple[float, float]:
    return float(np.percentile(values, 50)), float(np.percentile(values, 95))


def p50_p95(values: list[float]) -> dict[str, float]:
    return dict(zip(("p50_ms", "p95_ms"), percentiles(values)))


def proc_status_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux ≥ 4.0: write 5 to /proc/self/clear_refs)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def cpu_description() -> dict:
    model, flags = platform.processor(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and ":" in line:
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags") and ":" in line:
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return {"model": model, "isa": [f for f in ISA_FLAGS if f in flags]}


def evict_from_page_cache(paths: list[Path]) -> bool:
    """Drop the clean cached pages of these files (POSIX_FADV_DONTNEED): a cold read of them
    without dropping the whole machine's cache."""
    ok = True
    for path in paths:
        if not path.exists():
            continue
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        except OSError:
            ok = False
        finally:
            os.close(fd)
    return ok


def measure_enrollment(work: Path, backend, conf, vocabulary, enrolled: list, synth: Path, count: int) -> dict:
    """Photos/s of `enroll_items` on `count` real crops and of `enroll_image` on their 12 MP
    renderings, each into a fresh store with the benchmark's vocabulary (signature, commit, index
    add and save: what the service does per photo)."""
    from indexer.pipeline.enroll import enroll_items
    from indexer.serving.identifier import Identifier
    from indexer.serving.vocabularies import save_vocabulary
    from indexer.store.database import Store

    out = {}
    items = enrolled[:count]
    for mode in ("crops", "phone_12mp"):
        folder = work / f"enroll-{backend.model_id.replace(':', '-')}-{mode}"
        shutil.rmtree(folder, ignore_errors=True)
        store = Store(f"sqlite:///{folder / 'barkid.sqlite'}", folder)
        save_vocabulary(store, vocabulary, signature_conf=conf)
        identifier = Identifier.open(store, backend=backend)
        cpu = time.process_time()
        if mode == "crops":
            started = time.perf_counter()
            report = enroll_items(identifier, items, progress=False)
            done = report.enrolled
        else:
            payloads = [phone_jpeg(synth / i.path.parent.name / i.path.name, work / "phone" / f"{i.path.stem}.jpg")
                        for i in items]
            enroll_items(identifier, items[:1], progress=False)  # creates the tree and surface rows
            from indexer.store.schema import Surface
            with store.sessionmaker() as session:
                surface_id = session.scalars(select(Surface.id)).first()
            started, cpu = time.perf_counter(), time.process_time()
            done = 0
            for payload in payloads:
                identifier.enroll_image(surface_id, payload, "phone.jpg")
                done += 1
        seconds, cpu_s = time.perf_counter() - started, time.process_time() - cpu
        out[mode] = {"photos": done, "seconds": seconds, "photos_per_s": done / seconds, "cpu_s": cpu_s,
                     "photos_per_cpu_s": done / cpu_s}
        store.dispose()
        shutil.rmtree(folder, ignore_errors=True)
    return out


def compare_indexes(store, identifier, query_bows: np.ndarray, nprobes=(16, 32, 64), k: int = 200) -> dict:
    """Flat against the served index and IVF (nlist = √n, as `BowIndex.rebuild` builds it) on the
    same vectors: search ms (one thread) and their recall@k against the exact top k of flat."""
    from indexer.store.bow_index import BowIndex, database_bows

    ids, vectors = database_bows(store, identifier.descriptor_model, identifier.vocabulary_version)
    flat = BowIndex(vectors.shape[1], ivf_threshold=len(ids) + 1, fast_threshold=len(ids) + 1)
    flat.rebuild(ids, vectors)
    started = time.perf_counter()
    ivf = BowIndex(vectors.shape[1], ivf_threshold=1)
    ivf.rebuild(ids, vectors)
    ivf_build_s = time.perf_counter() - started
    del vectors

    def timed(index, q):
        t = time.perf_counter()
        found = index.search(q, k)
        return (time.perf_counter() - t) * 1e3, set(found.ids.tolist())

    exact, flat_ms = [], []
    for q in query_bows:
        ms, found = timed(flat, q)
        flat_ms.append(ms)
        exact.append(found)
    served_ms, served_recall = [], []
    for q, truth in zip(query_bows, exact):
        ms, found = timed(identifier.index, q)
        served_ms.append(ms)
        served_recall.append(len(found & truth) / max(1, len(truth)))
    out = {"n": len(ids), "flat": p50_p95(flat_ms), "ivf_nlist": int(ivf._index.nlist),
           "served": {"kind": identifier.index.kind, **identifier.index.parameters(), **p50_p95(served_ms),
                      f"recall_at_{k}": float(np.mean(served_recall))},
           "ivf_build_s": ivf_build_s, "ivf": {}}
    for nprobe in nprobes:
        ivf._index.nprobe = min(nprobe, ivf._index.nlist)
        ms_all, recalls = [], []
        for q, truth in zip(query_bows, exact):
            ms, found = timed(ivf, q)
            ms_all.append(ms)
            recalls.append(len(found & truth) / max(1, len(truth)))
        out["ivf"][str(nprobe)] = {**p50_p95(ms_all), f"recall_at_{k}": float(np.mean(recalls))}
    return out


def cold_and_warm_load(store, identifier, query_bows: np.ndarray) -> dict:
    """The `load` stage (candidate signatures of the top 200) warm (read once before), then with
    the database files evicted from the page cache before each query."""
    from indexer.serving.candidates import load_candidates
    from indexer.store.database import sqlite_files

    found = [identifier.index.search(q, identifier.candidates).ids for q in query_bows]
    files = [Path(p) for p in sqlite_files(store.url)]
    for ids in found:  # warm first: a later eviction would drop the pages of the earlier queries
        load_candidates(store, ids, descriptor_model=identifier.descriptor_model, gv_alpha=identifier.gv_alpha)
    out = {}
    for mode in ("warm", "cold"):
        ms = []
        for ids in found:
            if mode == "cold":
                evict_from_page_cache(files)
            t = time.perf_counter()
            load_candidates(store, ids, descriptor_model=identifier.descriptor_model, gv_alpha=identifier.gv_alpha)
            ms.append((time.perf_counter() - t) * 1e3)
        out[mode] = p50_p95(ms)
    return out


def patch_rates(photo: Path, precision: str, repeats: int = 3) -> dict:
    """Descriptors per second of each backend on the 500 keypoints of one working-size photo
    (the learned ones: 64×64 patches cut and described)."""
    import cv2

    from indexer.core.signatures import BackendUnavailable, compute_signature, make_backend, preset

    image = cv2.imread(str(photo), cv2.IMREAD_COLOR)
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    keypoints = compute_signature(image, None, make_backend("sift"), preset("sift")).keypoints
    out = {}
    for name in ("sift", "squeezebark", "deepbark"):
        try:
            backend = make_backend(name, precision)
        except BackendUnavailable as error:
            out[name] = {"error": str(error)}
            continue
        backend.describe(grey, keypoints)
        t, cpu = time.perf_counter(), time.process_time()
        for _ in range(repeats):
            backend.describe(grey, keypoints)
        seconds, cpu_s = (time.perf_counter() - t) / repeats, (time.process_time() - cpu) / repeats
        out[getattr(backend, "model_id", name)] = {"keypoints": len(keypoints), "ms": seconds * 1e3,
                                                   "per_s": len(keypoints) / seconds, "cpu_ms": cpu_s * 1e3,
                                                   "per_cpu_s": len(keypoints) / cpu_s}
    return out


def cpu_breakdown(identifier, payloads: list[bytes]) -> dict:
    """CPU ms (p50 / p95, this process) of decode, signature, and the rest of an identification
    (BoW search, load, GV, aggregation): what the wall times would be on an idle core; and the
    BoW search alone (CPU ms of the searching thread: FAISS runs one thread)."""
    from indexer.core.imageio import decode_image

    out: dict[str, list[float]] = {"decode": [], "signature": [], "search": [], "bow_search": []}
    for payload in payloads:
        t = time.process_time()
        image = decode_image(payload, max_side=identifier.signature_conf.max_side)
        out["decode"].append((time.process_time() - t) * 1e3)
        t = time.process_time()
        signature = identifier.maker.signature(image)
        signature_ms = (time.process_time() - t) * 1e3
        out["signature"].append(signature_ms)
        t = time.thread_time()
        identifier.index.search(signature.bow, identifier.candidates)
        out["bow_search"].append((time.thread_time() - t) * 1e3)
        t = time.process_time()
        identifier.identify(None, image=image, log=False)
        out["search"].append(max(0.0, (time.process_time() - t) * 1e3 - signature_ms))
    return {stage: p50_p95(v) for stage, v in out.items()}


def measure_size(args, work: Path, size: int, store, identifier, built_s: float | None,
                 queries: list[tuple[object, bytes]]) -> dict:
    """Every per-size figure: stages, CPU, RSS, sizes, rank-1, optional index / load / keypoints."""
    from indexer.serving.signature_maker import SignatureMaker

    payloads = [p for _, p in queries]
    for payload in payloads[:2]:  # warm-up: page cache, BLAS threads
        identifier.identify(payload, log=False)
    reset = reset_peak_rss()
    samples: dict[str, list[float]] = {s: [] for s in STAGES}
    cpu_ms: list[float] = []
    correct = 0
    query_bows = []
    for repeat in range(args.repeats):
        for (item, payload) in tqdm(queries, desc=f"identify {size} ({repeat + 1}/{args.repeats})", unit="query"):
            cpu = time.process_time()
            result = identifier.identify(payload, log=False)
            cpu_ms.append((time.process_time() - cpu) * 1e3)
            for stage in STAGES:
                samples[stage].append(result.timings_ms.get(stage, 0.0))
            if repeat == 0:
                correct += int(bool(result.candidates) and result.candidates[0].tree_ref == item.tree_ref)
    rss_mb, peak_mb = proc_status_mb("VmRSS"), proc_status_mb("VmHWM")
    cpu_stages = cpu_breakdown(identifier, payloads)
    geo = [identifier.identify(p, log=False, lat=46.5, lon=-71.5, radius_km=30.0).timings_ms["total"]
           for p in payloads[: max(2, len(payloads) // 2)]]
    folder = store.index_path.parent
    db_bytes = sum(p.stat().st_size for p in folder.glob("barkid.sqlite*"))
    index_bytes = store.index_path.stat().st_size if store.index_path.exists() else 0
    stages = {s: p50_p95(v) for s, v in samples.items()}
    p50 = stages["total"]["p50_ms"]
    out = {
        "enrolled_images": identifier.index.ntotal, "index_kind": identifier.index.kind,
        "index_nlist": int(getattr(identifier.index._index, "nlist", 0)),
        "index_nprobe": int(getattr(identifier.index._index, "nprobe", 0)),
        "index_parameters": identifier.index.parameters(),
        "candidates": identifier.candidates, "query_max_side": identifier.query_conf.max_side,
        "gv_threads": identifier.gv_threads, "stages": stages,
        "rank1_correct": f"{correct}/{len(queries)}", "cpu_per_query_ms": p50_p95(cpu_ms),
        "cpu_per_stage_ms": cpu_stages,
        "rss_mb": rss_mb, "peak_rss_during_queries_mb": peak_mb if reset else None,
        "database_bytes": db_bytes, "index_bytes": index_bytes,
        "bytes_per_photo": (db_bytes + index_bytes) / max(1, identifier.index.ntotal),
        "geo_total_p50_ms": percentiles(geo)[0],
        "speed_up_vs_thesis": THESIS_SECONDS_PER_QUERY * 1000.0 / p50,
        "build_seconds": built_s, "load_average_after": os.getloadavg(),
    }
    if args.index_compare or args.cold_load:
        from indexer.core.imageio import decode_image

        for _, payload in queries:
            image = decode_image(payload, max_side=identifier.query_conf.max_side)
            query_bows.append(identifier.maker.signature(image, conf=identifier.query_conf).bow)
        query_bows = np.stack(query_bows)
    if args.cold_load:
        out["load_cold_warm"] = cold_and_warm_load(store, identifier, query_bows)
    if args.index_compare:
        out["index_compare"] = compare_indexes(store, identifier, query_bows)
    variants = [(f"{k} keypoints", {"max_keypoints": k}, identifier.query_max_side) for k in args.query_keypoints]
    variants += [(f"working side {m}", {}, m) for m in args.query_max_side]
    served_side, served_threads = identifier.query_max_side, identifier.gv_threads
    variants += [(f"{t} GV threads", {}, served_side, t) for t in args.gv_threads]
    for label, change, side, *threads in variants:
        maker = identifier.maker
        identifier.maker = SignatureMaker(maker.backend, replace(maker.conf, **change), maker.vocabulary)
        identifier.query_max_side = side
        identifier.gv_threads = threads[0] if threads else served_threads
        try:
            totals, sig_ms, gv_ms, hits = [], [], [], 0
            for item, payload in queries:
                result = identifier.identify(payload, log=False)
                totals.append(result.timings_ms["total"])
                sig_ms.append(result.timings_ms["signature"])
                gv_ms.append(result.timings_ms["gv"])
                hits += int(bool(result.candidates) and result.candidates[0].tree_ref == item.tree_ref)
        finally:
            identifier.maker = maker
            identifier.query_max_side = served_side
            identifier.gv_threads = served_threads
        out.setdefault("query_variants", {})[label] = {
            "total": p50_p95(totals), "signature": p50_p95(sig_ms), "gv": p50_p95(gv_ms),
            "rank1_correct": f"{hits}/{len(queries)}"}
    return out


def run(args: argparse.Namespace) -> dict:
    from indexer.pipeline.demo import demo_signature_conf
    from indexer.pipeline.enroll import train_vocabulary_from
    from indexer.serving.backends import choose_descriptor, resolve_descriptors
    from indexer.serving.vocabularies import load_vocabulary

    work = Path(args.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    enrolled, held_out, synth = prepare_photos(work, args.trees, args.seed)
    queries = phone_queries(held_out[: args.queries], synth, work)
    results = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "cpu": cpu_description(),
                           "load_average_start": os.getloadavg(),
                           "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "")},
               "auto": asdict(choose_descriptor("auto")), "queries": len(queries),
               "query_photo": {"size": list(PHONE_SIZE), "jpeg_quality": PHONE_JPEG_QUALITY,
                               "kb": float(np.mean([len(p) for _, p in queries]) / 1024)},
               "repeats": args.repeats, "descriptors": {}, "skipped": []}
    if args.patch_rate:
        results["patch_rate"] = patch_rates(enrolled[0].path, args.precision)
        print("patch rate:", json.dumps(results["patch_rate"]), flush=True)
    names = args.descriptors
    if names is None:
        names = ["auto"] + (["deepbark"] if choose_descriptor("auto").descriptor == "sift" else ["sift"])
    for name in names:
        served = resolve_descriptors(name, args.precision)
        if served.companion is not None:  # the filler would need the companion's rows too
            reason = (f"{name} serves the fusion {served.backend.name}+{served.companion.name}: this benchmark "
                      f"builds filler for one descriptor; benchmarks/fusion_cost.py measures what the fusion adds")
            print(reason, flush=True)
            results["skipped"].append({"descriptor": name, "reason": reason})
            continue
        backend = served.backend
        if backend.model_id in results["descriptors"]:
            continue
        conf = demo_signature_conf(backend.name)
        cache: dict = {}

        def vocabulary_fn():
            if "v" not in cache:
                cache["v"] = train_vocabulary_from(enrolled, backend, conf, k=args.k, seed=0, progress=True)
            return cache["v"]

        entry = {"requested": name, "signature_conf": asdict(conf), "vocabulary_k": args.k, "sizes": {}}
        results["descriptors"][backend.model_id] = entry
        per_photo = None
        for size in args.sizes:
            if per_photo is not None:
                reason = disk_check(work, size, per_photo)
                if reason:
                    print(reason, flush=True)
                    results["skipped"].append({"descriptor": backend.model_id, "size": size, "reason": reason})
                    continue
            started = time.perf_counter()
            store, identifier, built = build_database(work, size, enrolled, backend, conf, vocabulary_fn, args.rebuild)
            built_s = time.perf_counter() - started if built else None
            if "enrollment" not in entry and args.enroll_photos:
                entry["enrollment"] = measure_enrollment(
                    work, backend, conf, load_vocabulary(store, backend.model_id), enrolled, synth, args.enroll_photos)
            r = measure_size(args, work, size, store, identifier, built_s, queries)
            entry["sizes"][str(size)] = r
            per_photo = r["bytes_per_photo"]
            print(f"identify photos={r['enrolled_images']} p50_ms={r['stages']['total']['p50_ms']:.1f} "
                  f"p95_ms={r['stages']['total']['p95_ms']:.1f} rss_mb={r['rss_mb']:.0f} "
                  f"descriptor={backend.model_id}", flush=True)
            store.dispose()
            if args.out:  # written after every size: a long run leaves what it has measured
                args.out.parent.mkdir(parents=True, exist_ok=True)
                args.out.write_text(json.dumps(results, indent=2, default=str))
    return results


def print_table(results: dict) -> None:
    m = results["machine"]
    print(f"\nCPU: {m['cpu']['model']}; {m['cpus']} CPUs; ISA: {' '.join(m['cpu']['isa'])}; "
          f"load average at start {m['load_average_start'][0]:.1f}; auto = {results['auto']['descriptor']} "
          f"({results['auto']['reason']})")
    q = results["query_photo"]
    print(f"queries: {results['queries']} × {results['repeats']}, {q['size'][0]}×{q['size'][1]} JPEG "
          f"q{q['jpeg_quality']}, {q['kb']:.0f} KB on average")
    if "patch_rate" in results:
        for model, r in results["patch_rate"].items():
            print(f"descriptor rate {model}: " + (r["error"] if "error" in r else
                                                  f"{r['per_s']:.0f} keypoints/s wall ({r['keypoints']} in {r['ms']:.0f} ms), "
                                                  f"{r['per_cpu_s']:.0f} per CPU second"))
    for model, entry in results["descriptors"].items():
        sizes = list(entry["sizes"])
        print(f"\nidentify latency, {model}, k={entry['vocabulary_k']}")
        if not sizes:
            continue
        side = entry["sizes"][sizes[0]].get("query_max_side")
        print(f"queries detected at a working size of {side} px (long side; enrolled photos at the preset's), "
              f"GV on {entry['sizes'][sizes[0]].get('gv_threads')} threads")
        print("| stage | " + " | ".join(f"{s} p50 / p95 (ms)" for s in sizes) + " |")
        print("|---|" + "---|" * len(sizes))
        for stage in STAGES:
            cells = [f"{entry['sizes'][s]['stages'][stage]['p50_ms']:.1f} / "
                     f"{entry['sizes'][s]['stages'][stage]['p95_ms']:.1f}" for s in sizes]
            print(f"| {stage} | " + " | ".join(cells) + " |")
        for s in sizes:
            r = entry["sizes"][s]
            peak = r["peak_rss_during_queries_mb"]
            print(f"{s}: CPU per query p50 {r['cpu_per_query_ms']['p50_ms']:.0f} ms, p95 "
                  f"{r['cpu_per_query_ms']['p95_ms']:.0f} ms; RSS {r['rss_mb']:.0f} MB"
                  + (f" (peak while querying {peak:.0f} MB)" if peak else "")
                  + f"; database {r['database_bytes'] / 2**20:.0f} MiB, index {r['index_bytes'] / 2**20:.1f} MiB, "
                  f"{r['bytes_per_photo'] / 1024:.1f} KiB per photo")
            c = r["cpu_per_stage_ms"]
            print(f"{s}: CPU p50 / p95 ms: decode {c['decode']['p50_ms']:.0f} / {c['decode']['p95_ms']:.0f}, "
                  f"signature {c['signature']['p50_ms']:.0f} / {c['signature']['p95_ms']:.0f}, BoW + load + GV + "
                  f"aggregate {c['search']['p50_ms']:.0f} / {c['search']['p95_ms']:.0f}"
                  + (f", of which BoW search {c['bow_search']['p50_ms']:.1f} / {c['bow_search']['p95_ms']:.1f}"
                     if "bow_search" in c else ""))
            print(f"{s}: index {r['index_kind']} ({json.dumps(r.get('index_parameters', {}))}) of "
                  f"{r['enrolled_images']}, rank-1 {r['rank1_correct']}, with lat/lon (30 km) p50 "
                  f"{r['geo_total_p50_ms']:.0f} ms, thesis 35.9 s / p50 = {r['speed_up_vs_thesis']:.0f}×, "
                  f"load average after {r['load_average_after'][0]:.1f}"
                  + (f", built in {r['build_seconds']:.0f} s" if r["build_seconds"] else ""))
            if "load_cold_warm" in r:
                c = r["load_cold_warm"]
                print(f"{s}: load stage cold p50 {c['cold']['p50_ms']:.1f} / p95 {c['cold']['p95_ms']:.1f} ms, "
                      f"warm p50 {c['warm']['p50_ms']:.1f} / p95 {c['warm']['p95_ms']:.1f} ms")
            if "index_compare" in r:
                c = r["index_compare"]
                v = c["served"]
                print(f"{s}: served {v['kind']} search p50 {v['p50_ms']:.2f} / p95 {v['p95_ms']:.2f} ms, "
                      f"recall@200 {v['recall_at_200']:.3f} against flat")
                print(f"{s}: flat search p50 {c['flat']['p50_ms']:.2f} / p95 {c['flat']['p95_ms']:.2f} ms; "
                      f"IVF nlist {c['ivf_nlist']} (built in {c['ivf_build_s']:.1f} s): " + "; ".join(
                          f"nprobe {p} p50 {v['p50_ms']:.2f} ms recall@200 {v['recall_at_200']:.3f}"
                          for p, v in c["ivf"].items()))
            for label, v in r.get("query_variants", {}).items():
                print(f"{s}: query at {label}: total p50 {v['total']['p50_ms']:.0f} ms (signature "
                      f"{v['signature']['p50_ms']:.0f}, GV {v['gv']['p50_ms']:.0f}), rank-1 {v['rank1_correct']}")
        if "enrollment" in entry:
            for mode, e in entry["enrollment"].items():
                print(f"enrollment {mode}: {e['photos_per_s']:.2f} photos/s wall ({e['photos']} in {e['seconds']:.1f} s), "
                      f"{e['photos_per_cpu_s']:.2f} photos per CPU second")
    for skipped in results["skipped"]:
        print(f"{skipped['descriptor']}: {skipped['reason']}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10000, 100000])
    parser.add_argument("--descriptors", nargs="+", default=None,
                        help="descriptor settings measured (default: auto, and deepbark when auto is sift)")
    parser.add_argument("--queries", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--trees", type=int, default=3, help="synthetic trees rendered (2 surfaces each)")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--k", type=int, default=1000, help="vocabulary size (thesis: 1000)")
    parser.add_argument("--precision", default="int8")
    parser.add_argument("--work-dir", default=str(Path(tempfile.gettempdir()) / "barkid-bench"),
                        help="the databases, one folder per size and descriptor (default: barkid-bench in "
                             "the system temp folder)")
    parser.add_argument("--rebuild", action="store_true", help="rebuild the databases")
    parser.add_argument("--enroll-photos", type=int, default=12, help="real photos timed for enrollment (0: skip)")
    parser.add_argument("--index-compare", action="store_true", help="flat vs IVF: search ms, recall@200")
    parser.add_argument("--cold-load", action="store_true", help="load stage with the database out of the page cache")
    parser.add_argument("--patch-rate", action="store_true", help="descriptors/s of SIFT, SqueezeBark, DeepBark")
    parser.add_argument("--query-keypoints", type=int, nargs="*", default=[],
                        help="also run the queries with this many query keypoints")
    parser.add_argument("--query-max-side", type=int, nargs="*", default=[],
                        help="also run the queries detected at this working size (enrolled ones unchanged)")
    parser.add_argument("--gv-threads", type=int, nargs="*", default=[],
                        help="also run the queries with GV's candidate groups on this many threads")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args(argv)
    if any(s < 1 for s in args.sizes) or args.queries < 1 or args.repeats < 1 or args.enroll_photos < 0:
        parser.error("sizes, --queries and --repeats must be positive")
    if any(k < 1 for k in args.query_keypoints + args.gv_threads) or any(m < 64 for m in args.query_max_side):
        parser.error("--query-keypoints and --gv-threads must be positive and --query-max-side at least 64")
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
