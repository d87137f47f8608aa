"""What a smaller query costs in retrieval: held-out test surfaces searched the way the service
searches (BoW top 200 → service GV), with each query photo detected at a smaller working size
and/or with fewer keypoints than the enrolled photos, which stay at the preset.

    .venv/bin/python benchmarks/query_working_size.py [--bars $BARKID_DATA_ROOT/bars]
        [--forests standard harsh] [--scales 1.0 0.8 0.7] [--keypoints 500 400 300]
        [--descriptor sift] [--work $BARKID_DATA_ROOT/querysize] [--out results.json]

Why scales: a 12 MP phone photo is decoded and detected at the working size (the preset's
1,600 px long side), so its bark appears at the scale of the enrolled photos. Detecting the query
at 1,280 px instead shows the same bark at 0.8 of that scale — which is what resizing an
evaluation crop by 0.8 (area interpolation, its mask with it) reproduces, at the crop's own size.
Query keypoints: the signature keeps keypoints in order of decreasing response, so a query with
γ = 400 is the first 400 of its 500 (`indexer.core.signatures.detect_keypoints`).

Per forest (BARS/<forest>-crops, its splits.json): the vocabulary is trained on the train and
validation surfaces (k = 1000, seed 0); the database is every photo of the test surfaces at the
preset; every test photo is a query at each (scale, keypoints) against the others (itself left
out). Two protocols, both ranked as the service ranks: the BoW top `--candidates` by GV match
count (service GV, α and ρ of `indexer.serving.defaults`), ties and the rest by BoW similarity.
- *all photos* (Table 3.4 protocol): relevant = the other photos of the query's surface;
  P@1 and mAP;
- *side → front* (what `benchmarks/service_accuracy.py` serves): side-lit queries (left_*, right_*)
  against the front-lit photos only; P@1 = right surface first.
Also printed: the signature time per scale (wall, one process) and GV time per query. The
end-to-end latency of a 12 MP photo at a working size is `benchmarks/identify.py
--query-max-side`.

For each (forest, scale, keypoints) one machine-readable line
``query_working_size forest=F scale=S keypoints=K p1=.. map=.. side_front_p1=..``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.detector_choice import cpu_model  # noqa: E402
from indexer.core import matching  # noqa: E402
from indexer.core.imageio import read_image, read_mask  # noqa: E402
from indexer.core.signatures import (  # noqa: E402
    Signature,
    compute_signature,
    compute_signatures,
    load_signature,
    make_backend,
    preset,
    save_signature,
)
from indexer.core.vocabulary import Vocabulary, train_vocabulary  # noqa: E402
from indexer.pipeline.evaluation import retrieval_metrics  # noqa: E402
from indexer.pipeline.evaluation.datasets import EvalItem, load_dataset  # noqa: E402
from indexer.serving.defaults import DEFAULT_CANDIDATES, GV_ALPHA, GV_RHO  # noqa: E402
from models.paths import data_root  # noqa: E402

SIDE_POSES = ("left", "right")
FRONT_POSE = "front"


def pose_of(item: EvalItem) -> str:
    """'front', 'left' or 'right' from a synth photo name (<surface>_<pose>_<n>.jpg)."""
    return item.path.stem.rsplit("_", 2)[-2]


def scaled_signature(item: EvalItem, scale: float, backend, conf, cache: Path) -> tuple[Signature, float]:
    """The signature of one photo resized by `scale` (cached), and its wall seconds (0 when cached)."""
    stat = item.path.stat()  # the same surface names recur across forests: key by the file itself
    source = hashlib.sha256(f"{item.path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}".encode()).hexdigest()[:16]
    path = cache / f"{item.path.stem}-{source}-s{scale:.3f}-{conf.key()}.npz"
    if path.is_file():
        return load_signature(path), 0.0
    started = time.perf_counter()
    image = read_image(item.path)
    mask = read_mask(item.mask_path) if item.mask_path else None
    size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
    image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    if mask is not None:
        mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
    signature = compute_signature(image, mask, backend, conf)
    seconds = time.perf_counter() - started
    path.parent.mkdir(parents=True, exist_ok=True)
    save_signature(path, signature)
    return signature, seconds


def ranked_scores(bow_sim: np.ndarray, gv: dict[int, int]) -> np.ndarray:
    """One score per database photo that orders them as the service does: GV-verified
    candidates by match count (ties by BoW), then every other photo by BoW.
    bow_sim (n,) in [-2, 0] (-||b_q - b_i||²), gv {column: accepted matches}."""
    score = bow_sim - 10.0
    for column, count in gv.items():
        score[column] = 10.0 + count + 1e-3 * bow_sim[column]
    return score


def search(query: Signature, keypoints: int, vocabulary: Vocabulary, database: list[Signature],
           db_bows: np.ndarray, db_neighbours: list[np.ndarray], columns: np.ndarray,
           candidates: int) -> tuple[np.ndarray, float]:
    """Service ranking of `query` (its first `keypoints` keypoints) over the database `columns`.
    Returns (len(columns),) scores and the GV seconds."""
    kp = query.keypoints[:keypoints]
    desc = query.descriptors[:keypoints]
    bow = vocabulary.bow(desc, descriptor_model=query.descriptor_model)
    sim = -matching.bow_distance(bow, db_bows[columns])
    top = np.argsort(-sim, kind="stable")[:candidates]
    started = time.perf_counter()
    nb_q = matching.spatial_neighbours(kp, GV_ALPHA)
    verified = matching.batched_geometric_verification(
        kp, desc, nb_q, [(database[columns[c]].descriptors, db_neighbours[columns[c]]) for c in top],
        alpha=GV_ALPHA, rho=GV_RHO)
    seconds = time.perf_counter() - started
    return ranked_scores(sim, {int(c): len(p) for c, p in zip(top, verified)}), seconds


def run_forest(args: argparse.Namespace, forest: str) -> dict:
    dataset = load_dataset(args.bars / f"{forest}-crops")
    backend = make_backend(args.descriptor, "int8")
    conf = preset(args.descriptor)
    work = args.work / forest
    test = dataset.photos_of(dataset.split("test")[: args.max_surfaces] if args.max_surfaces else dataset.split("test"))
    train = dataset.photos_of(dataset.split("train") + dataset.split("validation"))
    cache = args.work / "signatures"
    train_sigs = compute_signatures([(i.path, i.mask_path) for i in train], backend, conf, cache_dir=cache,
                                    desc=f"{forest} vocabulary photos")
    vocab_path = work / f"vocabulary-{backend.model_id.replace(':', '_')}-k{args.k}.npz"
    if vocab_path.is_file():
        vocabulary = Vocabulary.load(vocab_path)
    else:
        vocabulary = train_vocabulary([s.descriptors for s in train_sigs], k=args.k, seed=0,
                                      descriptor_model=backend.model_id)
        work.mkdir(parents=True, exist_ok=True)
        vocabulary.save(vocab_path)
    database = compute_signatures([(i.path, i.mask_path) for i in test], backend, conf, cache_dir=cache,
                                  vocabulary=vocabulary, desc=f"{forest} database")
    db_bows = np.stack([s.bow for s in database])
    db_neighbours = [matching.spatial_neighbours(s.keypoints, GV_ALPHA) for s in database]
    surfaces = np.array([i.surface_id for i in test])
    poses = np.array([pose_of(i) for i in test])
    front = np.flatnonzero(poses == FRONT_POSE)
    rows = []
    for scale in args.scales:
        sigs, sig_seconds = [], []
        for item in tqdm(test, desc=f"{forest} queries at scale {scale}", unit="photo", mininterval=1.0):
            sig, seconds = scaled_signature(item, scale, backend, conf, args.work / "scaled")
            sigs.append(sig)
            if seconds:
                sig_seconds.append(seconds)
        for keypoints in args.keypoints:
            all_scores, all_relevant, side_hits, side_total, gv_seconds = [], [], 0, 0, []
            for q, sig in enumerate(tqdm(sigs, desc=f"{forest} scale {scale} γ {keypoints}", unit="query",
                                         mininterval=1.0)):
                columns = np.delete(np.arange(len(test)), q)
                score, seconds = search(sig, keypoints, vocabulary, database, db_bows, db_neighbours, columns,
                                        args.candidates)
                gv_seconds.append(seconds)
                all_scores.append(score)
                all_relevant.append(surfaces[columns] == surfaces[q])
                if poses[q] in SIDE_POSES:
                    # the front-lit photos are a subset of `columns`: their scores as ranked above
                    # would mix in the side-lit photos' candidates, so the front gallery is searched apart
                    score_f, _ = search(sig, keypoints, vocabulary, database, db_bows, db_neighbours, front,
                                        args.candidates)
                    side_hits += int(surfaces[front[int(np.argmax(score_f))]] == surfaces[q])
                    side_total += 1
            summary = retrieval_metrics.summarise(all_scores, all_relevant)
            row = {"forest": forest, "scale": scale, "working_side_of_1600": round(1600 * scale),
                   "keypoints": keypoints, "queries": len(sigs),
                   "p1": summary["p_at_1"], "map": summary["map"],
                   "side_front_p1": side_hits / max(1, side_total), "side_queries": side_total,
                   "keypoints_mean": float(np.mean([min(len(s), keypoints) for s in sigs])),
                   "signature_ms_p50": float(np.median(sig_seconds) * 1000) if sig_seconds else None,
                   "gv_ms_p50": float(np.median(gv_seconds) * 1000)}
            rows.append(row)
            print(f"query_working_size forest={forest} scale={scale} keypoints={keypoints} "
                  f"p1={row['p1']:.3f} map={row['map']:.3f} side_front_p1={row['side_front_p1']:.3f} "
                  f"gv_ms={row['gv_ms_p50']:.1f}", flush=True)
    return {"forest": forest, "test_surfaces": len(set(surfaces)), "photos": len(test), "rows": rows}


def table(results: list[dict]) -> str:
    lines = ["| forest | query scale (working side) | query keypoints | P@1 | mAP | side → front P@1 | "
             "signature ms p50 (crops) | GV ms p50 |", "|---|---|---|---|---|---|---|---|"]
    for forest in results:
        base = next((r for r in forest["rows"] if r["scale"] == 1.0 and r["keypoints"] == max(
            x["keypoints"] for x in forest["rows"])), None)
        for r in forest["rows"]:
            delta = "" if base is None or r is base else f" ({r['map'] - base['map']:+.3f})"
            sig = "cached" if r["signature_ms_p50"] is None else f"{r['signature_ms_p50']:.0f}"
            lines.append(f"| {r['forest']} | {r['scale']} ({r['working_side_of_1600']}) | {r['keypoints']} | "
                         f"{r['p1']:.3f} | {r['map']:.3f}{delta} | {r['side_front_p1']:.3f} | {sig} | "
                         f"{r['gv_ms_p50']:.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bars", type=Path, default=data_root() / "bars")
    parser.add_argument("--forests", nargs="+", default=["standard", "harsh"])
    parser.add_argument("--scales", type=float, nargs="+", default=[1.0, 0.8, 0.7])
    parser.add_argument("--keypoints", type=int, nargs="+", default=[500, 400, 300])
    parser.add_argument("--descriptor", default="sift")
    parser.add_argument("--candidates", type=int, default=DEFAULT_CANDIDATES)
    parser.add_argument("--k", type=int, default=1000)
    parser.add_argument("--max-surfaces", type=int, help="only the first N test surfaces")
    parser.add_argument("--work", type=Path, default=data_root() / "querysize")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    if any(not (0.1 <= s <= 1.0) for s in args.scales) or any(k < 1 for k in args.keypoints):
        parser.error("--scales must be in [0.1, 1] and --keypoints positive")
    from threadpoolctl import threadpool_limits

    started = time.time()
    with threadpool_limits(limits=1, user_api="blas"):  # as the service: one BLAS thread per query
        results = [run_forest(args, forest) for forest in args.forests]
    print(f"\nCPU: {cpu_model()}; {os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.1f}; "
          f"{args.descriptor}; candidates {args.candidates}; GV α {GV_ALPHA} ρ {GV_RHO}; "
          f"{time.time() - started:.0f} s\n")
    print(table(results))
    out = args.out or args.work / "results.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"command": " ".join(sys.argv), "cpu": cpu_model(),
                               "load_average": os.getloadavg(), "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
