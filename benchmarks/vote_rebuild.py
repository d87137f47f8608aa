"""Time to the first answer at start when the vote index file is lost: built before it (`blocking`)
or on a thread while the bag of words answers (`background`, what `barkid serve` does).

    .venv/bin/python benchmarks/vote_rebuild.py --source DATA_DIR --work W --photos 400 --query PHOTO

DATA_DIR is a service data dir with an enrolled registry (e.g. `$BARKID_DATA_ROOT/registry-10k/data`,
which `benchmarks/registry.py grow` builds); it is only read. W/data gets a database of its first
`--photos` photos (their trees, surfaces, SIFT signature rows and BoW rows, the vocabulary and the
signature settings), copied once. Per mode, the vote index files are removed, `Identifier.open`
(SIFT, the `votes` pre-filter, one FAISS thread) is timed, then one identification of `--query`
(a photo file), and in the background mode the time until the built file serves. The BoW index is
built once before the first mode, so both modes open the same files.

Prints one line per mode `vote_rebuild mode=M photos=N descriptors=D open_s=.. first_answer_s=..
votes_serving_s=.. answered_from=..`, the ratio of the first answers, and the CPU and ISA flags.

With `--gallery G --impostors N` (G: the registry gallery, `$BARKID_DATA_ROOT/registry`), the query
photos of its first N never-enrolled surfaces (role ``novel``) are identified once through the
votes (each photo scoring the larger of GV and its vote check) and once through the bag of words'
candidates with GV alone (what serves while the votes are built): `impostors n=.. bow_higher=..
max_excess=..` and, per `--thresholds`, how many best-tree scores reach it under each.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.registry import machine  # noqa: E402
from indexer.core.signatures import make_backend  # noqa: E402
from indexer.serving.identifier import Identifier  # noqa: E402
from indexer.store.database import Store, sqlite_path  # noqa: E402

MODES = ("blocking", "background")
# (table, the WHERE that keeps the rows of the first photos), in foreign-key order
COPIED = (("settings", "1"), ("models", "1"), ("vocabularies", "1"),
          ("trees", "id IN (SELECT s.tree_id FROM src.surfaces s JOIN src.images i ON i.surface_id = s.id "
                    "WHERE i.id IN (SELECT id FROM kept))"),
          ("surfaces", "id IN (SELECT surface_id FROM src.images WHERE id IN (SELECT id FROM kept))"),
          ("images", "id IN (SELECT id FROM kept)"),
          ("signatures", "image_id IN (SELECT id FROM kept) AND descriptor_model LIKE 'sift:%'"),
          ("signature_bows", "signature_id IN (SELECT id FROM main.signatures)"))


def prepare(source: Path, data: Path, photos: int) -> Store:
    """A database under `data` of the first `photos` photos of `source` (copied once)."""
    store = Store(None, data)
    if store.index_generation() > 0:
        return store
    with sqlite3.connect(sqlite_path(store.url)) as db:
        db.execute("ATTACH DATABASE ? AS src", (f"file:{source / 'barkid.sqlite'}?mode=ro",))
        db.execute("CREATE TEMP TABLE kept AS SELECT id FROM src.images ORDER BY id LIMIT ?", (photos,))
        for table, where in COPIED:
            columns = ", ".join(r[1] for r in db.execute(f"PRAGMA main.table_info({table})"))
            db.execute(f"INSERT OR REPLACE INTO main.{table} ({columns}) SELECT {columns} FROM src.{table} "
                       f"WHERE {where}")
        db.commit()
    store.dispose()
    return Store(None, data)


def votes_files(store: Store) -> list[Path]:
    path = store.votes_path
    return [path, *(path.with_name(path.name + suffix) for suffix in (".json", ".photos.npz"))]


def measure(store: Store, mode: str, query: bytes) -> dict:
    for path in votes_files(store):
        path.unlink(missing_ok=True)
    started = time.perf_counter()
    identifier = Identifier.open(store, backend=make_backend("sift"), votes_rebuild=mode)
    opened = time.perf_counter() - started
    result = identifier.identify(query, log=False)
    answered = time.perf_counter() - started
    source = "votes" if "votes" in result.timings_ms else "bow"
    identifier.votes.wait_built()
    serving = time.perf_counter() - started
    status = identifier.votes.status()
    identifier.votes.close()
    return {"mode": mode, "photos": status["photos"], "descriptors": status["descriptors"], "kind": status["kind"],
            "nlist": status["nlist"], "open_s": round(opened, 2), "first_answer_s": round(answered, 2),
            "votes_serving_s": round(serving, 2), "answered_from": source, "novel": result.novel}


def impostors(store: Store, gallery: Path, surfaces: int, thresholds: list[float]) -> dict:
    """Best-tree scores of never-enrolled photos: votes (built) against the BoW's candidates."""
    manifest = json.loads((gallery / "manifest.json").read_text())
    first, last = manifest["roles"]["novel"]
    photos = []
    for index in range(first, min(last, first + surfaces)):
        folder = gallery / "photos" / f"RG-{index:06d}"
        photos += [folder / f"{shot}.jpg" for shot in json.loads((folder / "surface.json").read_text())["queries"]]
    votes = Identifier.open(store, backend=make_backend("sift"))
    bow = Identifier.open(store, backend=make_backend("sift"), prefilter="bow")
    pairs = []
    for photo in photos:
        data = photo.read_bytes()
        pairs.append([max([c.score for c in i.identify(data, log=False, top_k=1).candidates], default=0.0)
                      for i in (votes, bow)])
    scores = [(float(v), float(b)) for v, b in pairs]
    return {"n": len(scores), "bow_higher": sum(b > v for v, b in scores),
            "max_excess": max([b - v for v, b in scores], default=0.0),
            "reaching": {str(t): {"votes": sum(v >= t for v, _ in scores), "bow": sum(b >= t for _, b in scores)}
                         for t in thresholds},
            "scores": scores}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", type=Path, required=True)
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--photos", type=int, default=400)
    parser.add_argument("--query", type=Path, required=True)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--gallery", type=Path, default=None)
    parser.add_argument("--impostors", type=int, default=0, help="never-enrolled surfaces whose photos are scored")
    parser.add_argument("--thresholds", default="9.99,24")
    args = parser.parse_args(argv)
    store = prepare(args.source, args.work / "data", args.photos)
    query = args.query.read_bytes()
    Identifier.open(store, backend=make_backend("sift"), prefilter="bow")  # the BoW index, once
    rows = [measure(store, mode, query) for mode in MODES]
    for row in rows:
        print("vote_rebuild " + " ".join(f"{k}={v}" for k, v in row.items()))
    print(f"first_answer ratio background/blocking = {rows[1]['first_answer_s'] / rows[0]['first_answer_s']:.3f}")
    scored = None
    if args.gallery is not None and args.impostors:
        scored = impostors(store, args.gallery, args.impostors, [float(t) for t in args.thresholds.split(",")])
        print("impostors " + " ".join(f"{k}={v}" for k, v in scored.items() if k != "scores"))
    info = machine()
    print(f"cpu: {info}")
    if args.out is not None:
        args.out.write_text(json.dumps({"rows": rows, "impostors": scored, "machine": info}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
