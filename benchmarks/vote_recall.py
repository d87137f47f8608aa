"""Candidate recall of the vote pre-filter at registry size: which index, which descriptor.

    .venv/bin/python benchmarks/vote_recall.py --gallery G --work W [--variants pq32,ivfflat,pq16]
                     [--descriptors sift,deepbark] [--nprobes 16,64] [--neighbours 5,10] [--out FILE]

G and W are `benchmarks/registry.py`'s gallery and grown database (W/data). Every test query (a
side-lit photo, standard or harsh, of a surface enrolled front-lit) is read as the service reads
it (the crop upscaled to a 12 MP JPEG, decoded at the query working size) and described once by
the served `auto` maker: SIFT's signature and DeepBark's descriptors of the same keypoints; those
are cached in W/recall/. Every enrolled descriptor of a model is read from the database once
(W/recall/enrolled-<model>.npy). Per (descriptor, index variant, nprobe, K) the queries vote as
the service votes (`indexer.store.vote_index.lnbnn_votes`) and the rank of the query's own tree
among the voted photos is recorded: recall@k is the share of queries whose tree has a photo among
the first k (the service hands the first 200 to GV). `rootsift` votes with the stored SIFT rows and the
queries' SIFT descriptors through RootSIFT (no re-enrolment: a transform of what is stored);
`rootsift-pcaw` then PCA-whitened (fitted on enrolled rows, never a query) and l2-normalised. `fused` sums both descriptors' votes, each
scaled by its best photo's. Variants: `pq32` (the served IVF-PQ, 32 bytes a descriptor),
`pq16`, `sq8` (8 bits a dimension), `ivfflat` (no compression: what quantisation costs); `rule`
(PQ32 as a rebuild makes it now: `VoteIndex.nlist_for` lists, TRAIN_PER_LIST training rows a
list, HNSW quantiser from HNSW_LISTS lists, built by `VoteIndex.reset`) and `l<N>` (the same
with N lists: at 10⁴ photos the lists and probes of a larger registry). `--query-descriptors`
lets only each query's strongest N vote (its first N rows: keypoints are stored strongest first);
`--query-keypoints N` describes the queries with N SIFT keypoints instead of the served 500 (the
enrolled photos keep theirs), so `--query-keypoints 2000 --query-descriptors 500,1000,all` asks
whether a query that offers more of its keypoints meets more of an enrolled photo's.
One line per row: `vote_recall photos=N descriptor=D index=V nprobe=P K=K query_descriptors=Q
recall1=.. recall200=.. standard200=.. harsh200=.. bytes_per_descriptor=B ms_per_query=T`; all
rows to --out as JSON.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import faiss
import numpy as np
from sqlalchemy import select
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

import registry  # noqa: E402  (the registry benchmark's gallery, store and query helpers)

from indexer.core.imageio import decode_image  # noqa: E402
from indexer.core.signatures import root_sift  # noqa: E402
from indexer.store.schema import SignatureRecord  # noqa: E402
from indexer.store.vote_index import (  # noqa: E402
    HNSW_EF_SEARCH,
    TRAIN_PER_LIST,
    TRAIN_VECTORS,
    VoteIndex,
    database_descriptors,
    lnbnn_votes,
    vote_ids,
)

RANKS = (1, 10, 50, 200)
MISSING = 10**9


def cached_queries(work: Path, gallery: Path, keypoints: int | None = None) -> dict:
    """Test queries' SIFT keypoints' descriptors of both models, their trees and light:
    {"sift": [(n, 128)], "deepbark": [(n, 128)], "trees": [str], "harsh": (q,) bool}. With
    `keypoints`, SIFT's alone at that many keypoints a query instead of the served γ (strongest
    first, so the first γ rows are the served signature's), cached apart."""
    cache = work / "recall" / ("queries.npz" if keypoints is None else f"queries-k{keypoints}.npz")
    if cache.exists():
        data = np.load(cache, allow_pickle=True)
        return {k: list(data[k]) if k != "harsh" else data[k] for k in data.files}
    plan = registry.load_plan(gallery)
    store = registry.open_store(work)
    identifier = registry.Identifier.open(store, descriptor="auto" if keypoints is None else "sift", prefilter="bow")
    conf = identifier.query_conf if keypoints is None else replace(identifier.query_conf, max_keypoints=keypoints)
    out = {"sift": [], "deepbark": [], "trees": [], "harsh": []}
    for index, path in tqdm(registry.queries(gallery, plan, "test"), desc="describe queries", unit="query"):
        image = decode_image(registry.twelve_mp_jpeg(path), name=path.name, max_side=identifier.query_conf.max_side)
        signature, companion = identifier.maker.signatures(image, None, conf=conf)
        out["sift"].append(signature.descriptors)
        out["deepbark"].append(companion.descriptors if companion is not None else np.zeros((0, 128), np.float32))
        out["trees"].append(registry.surface_name(index))
        out["harsh"].append(path.name.startswith("harsh"))
    out["harsh"] = np.array(out["harsh"])
    out["models"] = [identifier.descriptor_model, str(identifier.maker.companion_model)]
    out["keypoints"] = [conf.max_keypoints]
    store.dispose()
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, **{k: np.array(v, dtype=object) if k in ("sift", "deepbark") else np.array(v) for k, v in out.items()})
    return out


def enrolled(work: Path, model: str) -> tuple[np.ndarray, np.ndarray, dict[int, str]]:
    """Every enrolled descriptor of `model` (N, 128) float32 (memory-mapped), their vote ids (N,)
    and image id -> tree."""
    folder = work / "recall"
    name = model.split(":")[0]
    vectors, ids = folder / f"enrolled-{name}.npy", folder / f"enrolled-{name}-ids.npy"
    store = registry.open_store(work)
    with store.sessionmaker() as session:
        trees = {int(i): ref for i, ref in session.query(registry.ImageRecord.id, registry.Tree.external_ref)
                 .join(registry.Surface, registry.ImageRecord.surface_id == registry.Surface.id)
                 .join(registry.Tree, registry.Surface.tree_id == registry.Tree.id).all()}
        rows = session.execute(select(SignatureRecord.image_id, SignatureRecord.descriptor_rows)
                               .where(SignatureRecord.descriptor_model == model)
                               .order_by(SignatureRecord.image_id)).all()
    if not ids.exists():
        total = sum(int(n) for _, n in rows)
        out = np.lib.format.open_memmap(vectors, mode="w+", dtype=np.float32, shape=(total, 128))
        labels, at = np.zeros(total, np.int64), 0
        image_ids = [int(i) for i, _ in rows]
        for start in tqdm(range(0, len(image_ids), 512), desc=f"read {name}", unit="512 photos"):
            chunk = image_ids[start:start + 512]
            found = database_descriptors(store, model, chunk)
            for image_id in chunk:
                d = found[image_id]
                out[at:at + len(d)], labels[at:at + len(d)] = d, vote_ids(image_id, len(d))
                at += len(d)
        out.flush()
        np.save(ids, labels)
    store.dispose()
    return np.load(vectors, mmap_mode="r"), np.load(ids), trees


SIFT_ROWS = ("sift", "rootsift", "rootsift-pcaw")  # descriptors made from the stored SIFT rows


def pca_whitening(vectors: np.ndarray, seed: int = 0):
    """A PCA-whitening of RootSIFT fitted on TRAIN_VECTORS enrolled rows drawn at random (never a
    query): x -> l2-normalised ((root(x) - mean) @ V / sqrt(eigenvalues)). (N, 128) -> (N, 128)."""
    rng = np.random.default_rng(seed)
    sample = root_sift(vectors[np.sort(rng.choice(len(vectors), min(TRAIN_VECTORS, len(vectors)), replace=False))])
    mean = sample.mean(axis=0)
    eigenvalues, eigenvectors = np.linalg.eigh(np.cov(sample - mean, rowvar=False))
    projection = (eigenvectors / np.sqrt(np.maximum(eigenvalues, 1e-9))).astype(np.float32)

    def transform(x: np.ndarray) -> np.ndarray:
        y = (root_sift(x) - mean) @ projection
        return (y / np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-12)).astype(np.float32)
    return transform


def transformed(vectors: np.ndarray, transform, chunk: int = 1_000_000) -> np.ndarray:
    """The stored rows (N, 128) through a row-wise transform, in chunks (memory: one copy)."""
    out = np.empty(vectors.shape, np.float32)
    for start in range(0, len(vectors), chunk):
        out[start:start + chunk] = transform(vectors[start:start + chunk])
    return out


def lists_index(variant: str, vectors: np.ndarray) -> faiss.Index:
    """``rule`` / ``l<N>``: an empty PQ32 index trained as `VoteIndex.reset` trains it, on
    TRAIN_PER_LIST rows a list drawn at random (`train_vectors_for`)."""
    served = VoteIndex(128)
    nlist = served.nlist_for(len(vectors)) if variant == "rule" else int(variant[1:])
    count = served.train_vectors_for(len(vectors)) if variant == "rule" else min(len(vectors), nlist * TRAIN_PER_LIST)
    rng = np.random.default_rng(0)
    served.reset(nlist, np.ascontiguousarray(vectors[np.sort(rng.choice(len(vectors), count, replace=False))]))
    print(f"trained nlist={served.nlist} on={count} quantizer={served.quantizer}", flush=True)
    return served._index


def build(variant: str, vectors: np.ndarray, ids: np.ndarray) -> tuple[faiss.Index, int]:
    """One IVF index of the variant over every vector (lists as the service picked them before
    `rule`, trained on TRAIN_VECTORS drawn at random), and its bytes a descriptor."""
    if variant == "rule" or variant.startswith("l"):
        index = lists_index(variant, vectors)
        for start in tqdm(range(0, len(vectors), 500_000), desc=f"add {variant}", unit="500k"):
            index.add_with_ids(np.ascontiguousarray(vectors[start:start + 500_000]), ids[start:start + 500_000])
        return index, 32 + 8
    rng = np.random.default_rng(0)
    training = np.ascontiguousarray(vectors[np.sort(rng.choice(len(vectors), min(TRAIN_VECTORS, len(vectors)),
                                                                replace=False))])
    nlist = min(int(2 ** round(np.log2(4 * np.sqrt(len(vectors))))), len(training) // 39)
    quantizer = faiss.IndexFlatL2(128)
    if variant == "ivfflat":
        index, size = faiss.IndexIVFFlat(quantizer, 128, nlist), 512
    elif variant == "sq8":
        index, size = faiss.IndexIVFScalarQuantizer(quantizer, 128, nlist, faiss.ScalarQuantizer.QT_8bit), 128
    elif variant.startswith("pq"):
        m = int(variant[2:])
        index, size = faiss.IndexIVFPQ(quantizer, 128, nlist, m, 8), m
    else:
        raise SystemExit(f"unknown variant {variant!r}")
    index.train(training)
    for start in tqdm(range(0, len(vectors), 500_000), desc=f"add {variant}", unit="500k"):
        index.add_with_ids(np.ascontiguousarray(vectors[start:start + 500_000]), ids[start:start + 500_000])
    return index, size + 8  # + the 8-byte id


def set_nprobe(index: faiss.Index, nprobe: int) -> None:
    """nprobe lists searched, and the HNSW quantiser's candidates as `VoteIndex` sets them."""
    ivf = faiss.extract_index_ivf(index)
    ivf.nprobe = nprobe
    quantizer = faiss.downcast_index(ivf.quantizer)
    if isinstance(quantizer, faiss.IndexHNSW):
        quantizer.hnsw.efSearch = max(HNSW_EF_SEARCH, nprobe)


def quantizer_of(index: faiss.Index) -> str:
    return "hnsw" if isinstance(faiss.downcast_index(faiss.extract_index_ivf(index).quantizer), faiss.IndexHNSW) else "flat"


def votes(index: faiss.Index, descriptors: np.ndarray, neighbours: int) -> tuple[np.ndarray, np.ndarray]:
    distances, labels = index.search(np.ascontiguousarray(descriptors, np.float32), neighbours + 1)
    return lnbnn_votes(distances, labels, neighbours)


def tree_rank(ids: np.ndarray, weights: np.ndarray, tree: str, trees: dict[int, str]) -> int:
    """Position of the first photo of `tree` among the photos by votes (MISSING: none voted)."""
    order = np.lexsort((ids, -weights))
    return next((rank for rank, i in enumerate(ids[order]) if trees.get(int(i)) == tree), MISSING)


def fused(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Both descriptors' votes summed per photo, each scaled by its best photo's."""
    ids = np.union1d(a[0], b[0])
    total = np.zeros(len(ids))
    for photo_ids, weights in (a, b):
        if len(weights):
            total[np.searchsorted(ids, photo_ids)] += weights / weights.max()
    return ids, total


def row(ranks: list[int], harsh: np.ndarray, **fields) -> dict:
    r = np.array(ranks)
    return fields | {f"recall{k}": round(float((r < k).mean()), 4) for k in RANKS} | {
        "standard200": round(float((r[~harsh] < 200).mean()), 4), "harsh200": round(float((r[harsh] < 200).mean()), 4)}


def print_row(r: dict) -> None:
    print("vote_recall " + " ".join(f"{k}={v}" for k, v in r.items() if k not in ("recall10", "recall50")), flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--gallery", type=Path, required=True)
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--variants", default="pq32,ivfflat,pq16")
    parser.add_argument("--descriptors", default="sift,deepbark")
    parser.add_argument("--nprobes", default="16")
    parser.add_argument("--neighbours", default="5")
    parser.add_argument("--query-descriptors", default="all", help="the strongest N of each query vote (all, 300)")
    parser.add_argument("--query-keypoints", type=int, default=None,
                        help="describe each query with this many SIFT keypoints (SIFT-row descriptors only)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    print("machine", json.dumps(registry.machine()), flush=True)
    queries = cached_queries(args.work, args.gallery, args.query_keypoints)
    harsh = np.asarray(queries["harsh"], bool)
    caps = [None if c == "all" else int(c) for c in args.query_descriptors.split(",")]
    rows: list[dict] = []
    for variant in args.variants.split(","):
        found: dict[tuple, dict[str, list]] = {}
        for descriptor in args.descriptors.split(","):
            model = queries["models"][0 if descriptor in SIFT_ROWS else 1]
            vectors, ids, trees = enrolled(args.work, model)
            described = queries["sift" if descriptor in SIFT_ROWS else "deepbark"]
            if descriptor in ("rootsift", "rootsift-pcaw"):
                transform = root_sift if descriptor == "rootsift" else pca_whitening(vectors)
                vectors, described = transformed(vectors, transform), [transform(d) for d in described]
            index, size = build(variant, vectors, ids)
            for nprobe, k, cap in itertools.product(map(int, args.nprobes.split(",")),
                                                    map(int, args.neighbours.split(",")), caps):
                set_nprobe(index, nprobe)
                started = time.perf_counter()
                got = [votes(index, d[:cap], k) for d in described]
                ms = (time.perf_counter() - started) * 1e3 / len(got)
                found.setdefault((nprobe, k, cap), {})[descriptor] = got
                ranks = [tree_rank(*v, t, trees) for v, t in zip(got, queries["trees"])]
                rows.append(row(ranks, harsh, photos=len(trees), descriptor=descriptor, index=variant, nprobe=nprobe,
                                K=k, query_descriptors=cap or "all", quantizer=quantizer_of(index),
                                nlist=int(faiss.extract_index_ivf(index).nlist),
                                bytes_per_descriptor=size, ms_per_query=round(ms, 1)))
                print_row(rows[-1])
            del index
        for (nprobe, k, cap), both in found.items():
            if {"sift", "deepbark"} <= both.keys():
                ranks = [tree_rank(*fused(a, b), t, trees)
                         for a, b, t in zip(both["sift"], both["deepbark"], queries["trees"])]
                rows.append(row(ranks, harsh, photos=len(trees), descriptor="fused", index=variant, nprobe=nprobe, K=k,
                                query_descriptors=cap or "all", bytes_per_descriptor=2 * size, ms_per_query=None))
                print_row(rows[-1])
    if args.out:
        args.out.write_text(json.dumps({"machine": registry.machine(), "command": registry.portable_text(" ".join(sys.argv)),
                                        "test_queries": len(queries["trees"]), "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
