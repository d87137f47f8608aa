"""A tree's sightings page among many logged identifications (`identification_candidates`).

    .venv/bin/python benchmarks/sightings.py --work W [--identifications 100000] [--trees 1000] [--url URL]

Fills a fresh database (W/sightings.sqlite, or `--url`) with `--identifications` log rows, each
naming 5 trees drawn from `--trees` (3 at or above the threshold), their candidate rows written by
`log_candidates` as identify writes them, then times `sightings_of` — what
`GET /v1/trees/{id}/identifications` runs — for pages of 50: the newest page of a tree, a page deep
in its history, and a key's own page, 50 times each. Prints one line per page kind
`sightings identifications=N kind=K p50_ms=.. p95_ms=..`, the CPU and ISA, and last
`sightings identifications=N page_p95_ms=X` (the worst kind).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.registry import machine  # noqa: E402
from indexer.serving.kept_identifications import log_candidates, sightings_of  # noqa: E402
from indexer.store.database import Store  # noqa: E402
from indexer.store.keys import create_api_key  # noqa: E402
from indexer.store.schema import IdentificationLog  # noqa: E402

CHUNK = 2000


def fill(store: Store, count: int, trees: int, seed: int = 0) -> list[int]:
    """`count` log rows with their candidate rows; returns the two key ids used."""
    rng = np.random.default_rng(seed)
    with store.session() as session:
        keys = [create_api_key(session, "identify")[1] for _ in range(2)]
        session.flush()
        key_ids = [k.id for k in keys]
    for start in range(0, count, CHUNK):
        with store.session() as session:
            for i in range(start, min(count, start + CHUNK)):
                picked = rng.choice(trees, size=5, replace=False) + 1
                scores = sorted(rng.uniform(0, 60, 5), reverse=True)
                result = {"threshold": 20.0, "novel": False, "ambiguous": False, "candidates": [
                    {"tree_id": int(t), "score": float(s), "image_id": int(t) * 10} for t, s in zip(picked, scores)]}
                row = IdentificationLog(key_id=key_ids[i % 2], result=result, novel=False, latency_ms=1.0)
                session.add(row)
                session.flush()
                log_candidates(session, row)
    return key_ids


def timed(store: Store, runs: int, call) -> list[float]:
    out = []
    for _ in range(runs):
        with store.sessionmaker() as session:
            start = time.perf_counter()
            call(session)
            out.append((time.perf_counter() - start) * 1000)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--identifications", type=int, default=100_000)
    parser.add_argument("--trees", type=int, default=1000)
    parser.add_argument("--url")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    url = args.url or f"sqlite:///{(args.work / 'sightings.sqlite').resolve()}"
    store = Store(url, args.work)
    print(json.dumps(machine()))
    started = time.perf_counter()
    key_ids = fill(store, args.identifications, args.trees)
    print(f"filled {args.identifications} identifications in {time.perf_counter() - started:.0f} s", flush=True)
    with store.sessionmaker() as session:
        _, deep = sightings_of(session, 7, None, None, 150)  # a cursor three pages down
    kinds = {"newest": lambda s: sightings_of(s, 7, None, None, 50),
             "deep": lambda s: sightings_of(s, 7, None, deep, 50),
             "own_key": lambda s: sightings_of(s, 7, key_ids[1], None, 50)}
    worst = 0.0
    for kind, call in kinds.items():
        times = timed(store, 50, call)
        p50, p95 = np.percentile(times, 50), np.percentile(times, 95)
        worst = max(worst, p95)
        print(f"sightings identifications={args.identifications} kind={kind} p50_ms={p50:.2f} p95_ms={p95:.2f}")
    print(f"sightings identifications={args.identifications} page_p95_ms={worst:.2f}")
    store.dispose()


if __name__ == "__main__":
    main()
