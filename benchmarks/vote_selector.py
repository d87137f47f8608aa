"""What leaving photos out inside the vote search costs: search time with and without a selector.

    .venv/bin/python benchmarks/vote_selector.py --work W [--queries 20] [--flat-photos 300]
                     [--kinds ivfpq,flat] [--forms none,served,...] [--out FILE]

W is `benchmarks/registry.py`'s grown work folder, read only: its saved vote index
(W/data/barkid.votes.faiss, the served IVF-PQ kind), its cached test queries and enrolled SIFT
descriptors (W/recall/, `benchmarks/vote_recall.py`) and, through SQLite's ``immutable`` open,
which tree each photo shows. A flat index is built in memory from the first `--flat-photos`
enrolled photos' descriptors. Per index kind and filter the queries (SIFT, 500 descriptors a
photo) search their K + 1 neighbours as `VoteIndex.search` does:

- ``none``: no selector (the unfiltered search);
- ``served``: `VoteIndex.selector` (fewer left out than admitted: ``IDSelectorNot`` of a batch
  of theirs, else the bitmap), its building included;
- ``not-batch-left-out``: ``IDSelectorNot`` of one batch of every left-out descriptor id;
- ``batch-admitted``: one ``IDSelectorBatch`` of every admitted descriptor id, building included;
- ``bitmap``: one ``IDSelectorBitmap`` over descriptor ids (512 bytes a photo id), building included.

Filters: ``own-tree-out`` (every photo of the query's tree left out, the gallery recalibration),
``geo-1%`` / ``geo-10%`` / ``geo-50%`` (that share of photos admitted, drawn at random: a geo
radius). Prints the CPU, one line per (kind, filter, form) with p50 ms a query and the ratio to
``none``, and writes every row to --out as JSON. FAISS runs on one thread (the machine is shared).
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import time
from pathlib import Path

import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import registry  # noqa: E402  (machine())

from indexer.store.vote_index import EMPTY, KEYPOINT_BITS, VoteIndex, _descriptor_ids  # noqa: E402

FORMS = ("none", "served", "not-batch-left-out", "batch-admitted", "bitmap")
SHARES = (0.01, 0.10, 0.50)


def photo_trees(work: Path) -> tuple[dict[int, int], dict[str, int]]:
    """image id -> tree id and tree external ref -> tree id, read without writing anything."""
    uri = f"file:{work / 'data' / 'barkid.sqlite'}?immutable=1"
    with sqlite3.connect(uri, uri=True) as db:
        trees = dict(db.execute("select images.id, surfaces.tree_id from images join surfaces on surfaces.id = images.surface_id"))
        refs = dict(db.execute("select external_ref, id from trees"))
    return {int(i): int(t) for i, t in trees.items()}, {str(r): int(i) for r, i in refs.items()}


def flat_index(work: Path, photos: int) -> VoteIndex:
    """A flat VoteIndex of the first `photos` enrolled photos' SIFT descriptors (from the cache)."""
    ids = np.load(work / "recall" / "enrolled-sift-ids.npy", mmap_mode="r")
    descriptors = np.load(work / "recall" / "enrolled-sift.npy", mmap_mode="r")
    images = np.asarray(ids) >> KEYPOINT_BITS
    chosen = np.unique(images)[:photos]
    end = int(np.searchsorted(images, chosen[-1], side="right"))
    index = VoteIndex(descriptors.shape[1])
    bounds = np.searchsorted(images[:end], chosen)
    for image_id, start, stop in zip(chosen.tolist(), bounds.tolist(), [*bounds[1:].tolist(), end]):
        index.add(image_id, np.asarray(descriptors[start:stop], np.float32))
    return index


def selector_of(index: VoteIndex, form: str, allowed: np.ndarray):
    """(selector, what must stay alive) of one form for the admitted photos `allowed` (m,)."""
    if form == "served":
        return index.selector(allowed), None
    held = np.fromiter(index._counts, np.int64, len(index._counts))
    counts = np.fromiter(index._counts.values(), np.int64, len(index._counts))
    admitted = np.isin(held, allowed)
    if form == "batch-admitted":
        return faiss.IDSelectorBatch(_descriptor_ids(held[admitted], counts[admitted])), None
    if form == "not-batch-left-out":
        batch = faiss.IDSelectorBatch(_descriptor_ids(held[~admitted], counts[~admitted]))
        return faiss.IDSelectorNot(batch), batch
    bits = np.zeros((int(held.max()) + 1, (1 << KEYPOINT_BITS) // 8), np.uint8)
    bits[held[admitted]] = 0xFF
    bits = bits.ravel()
    return faiss.IDSelectorBitmap(len(bits) * 8, faiss.swig_ptr(bits)), bits


def time_form(index: VoteIndex, queries: list[np.ndarray], allowed: list[np.ndarray | None], form: str) -> dict:
    """ms a query (p50, mean) of one selector form, its building included."""
    times, held = [], 0
    for query, admit in zip(queries, allowed):
        start = time.perf_counter()
        params = None
        if form != "none":
            selector, keep = selector_of(index, form, admit)
            if selector is EMPTY:
                continue
            params = index._parameters(selector)
        _, labels = index._index.search(np.ascontiguousarray(query, np.float32), index.neighbours + 1, params=params)
        times.append((time.perf_counter() - start) * 1000)
        if form != "none":
            held += int(np.isin(labels >> KEYPOINT_BITS, admit).mean() == 1.0)
    return {"p50_ms": float(np.median(times)), "mean_ms": float(np.mean(times)), "all_admissible": held}


def filters(index: VoteIndex, trees: dict[int, int], own: list[int], rng) -> dict[str, list[np.ndarray]]:
    """filter name -> the admitted image ids (m,) of each query."""
    held = np.array(sorted(index.image_ids()), np.int64)
    tree_of = np.array([trees[i] for i in held.tolist()])
    out = {"own-tree-out": [held[tree_of != t] for t in own]}
    for share in SHARES:
        out[f"geo-{share:.0%}"] = [np.sort(rng.choice(held, max(1, round(share * len(held))), replace=False))
                                   for _ in own]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--flat-photos", type=int, default=300)
    parser.add_argument("--kinds", default="ivfpq,flat", help="comma-separated: ivfpq, flat")
    parser.add_argument("--forms", default=",".join(FORMS), help="comma-separated, none first")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    faiss.omp_set_num_threads(1)
    print(json.dumps(registry.machine()), flush=True)
    trees, refs = photo_trees(args.work)
    cached = np.load(args.work / "recall" / "queries.npz", allow_pickle=True)
    queries = list(cached["sift"][:args.queries])
    own = [refs[str(r)] for r in cached["trees"][:args.queries]]
    rng = np.random.default_rng(0)
    rows = []
    kinds = {"ivfpq": lambda: VoteIndex.load(args.work / "data" / "barkid.votes.faiss"),
             "flat": lambda: flat_index(args.work, args.flat_photos)}
    forms = args.forms.split(",")
    for kind, make in ((k, kinds[k]) for k in args.kinds.split(",")):
        index = make()
        print(f"{kind}: {len(index.image_ids())} photos, {index.ntotal} descriptors", flush=True)
        flat_trees = own if kind == "ivfpq" else [trees[min(index.image_ids())]] * len(queries)
        baseline = None
        for name, allowed in filters(index, trees, flat_trees, rng).items():
            for form in forms:
                if form == "none" and baseline is not None:
                    row = baseline
                else:
                    row = time_form(index, queries, allowed, form)
                    baseline = baseline or row
                row = {**row, "kind": kind, "filter": name, "form": form, "ratio": row["p50_ms"] / baseline["p50_ms"],
                       "photos": len(index.image_ids()), "descriptors": index.ntotal, "queries": len(queries)}
                rows.append(row)
                print(f"vote_selector kind={kind} filter={name} form={form} p50_ms={row['p50_ms']:.1f} "
                      f"ratio={row['ratio']:.2f} all_admissible={row['all_admissible']}/{len(queries)}", flush=True)
        del index
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"machine": registry.machine(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
