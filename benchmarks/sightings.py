"""A tree's sightings page among many logged identifications (`identification_candidates`).

    .venv/bin/python benchmarks/sightings.py --work W [--identifications 100000] [--trees 1000]
                                             [--url URL | --postgres] [--http]

Fills a fresh database (W/sightings.sqlite, W/data/barkid.sqlite with `--http`, `--url`, or with
`--postgres` one on a PostgreSQL server started under W by `tests/support/postgres.py`) with
`--trees` trees and `--identifications` log rows, each naming 5 of the trees (3.3 at or above the
threshold on average), their candidate rows written by `log_candidates` as identify writes them,
then times `sightings_of` — what `GET /v1/trees/{id}/identifications` runs — for pages of 50: the
newest page of a tree, a page deep in its history, and a key's own page, 50 times each. Prints the
CPU and ISA, one line per page kind `sightings identifications=N kind=K p50_ms=.. p95_ms=..` and
`sightings identifications=N page_p95_ms=X` (the worst kind).

`--http` then starts a real `barkid serve` on 127.0.0.1 (a free port) on that database, W/data
its data dir (`tests/support/server.py`, as the service tests start it; with no vocabulary the
service is up but not ready to identify, which a tree page does not need), and asks for the same
pages with httpx: the newest and the deep page with an admin key (every key's sightings, as
`sightings_of` without a key), the deep one by the cursor the API returned three pages down, and
a key's own newest page with that identify key. Each page's ids are checked against
`sightings_of` first; then 5 warm-up requests and 50 timed ones per kind, on one keep-alive
connection. Prints `sightings_http identifications=N kind=K p50_ms=.. p95_ms=..` per kind and last
`sightings identifications=N http_page_p95_ms=X` (the worst kind). The server is stopped on the
way out, whatever happened.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import httpx
import numpy as np
from sqlalchemy import func, select

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.registry import machine  # noqa: E402
from indexer.serving.kept_identifications import log_candidates, sightings_of  # noqa: E402
from indexer.store.database import Store, default_database_url  # noqa: E402
from indexer.store.keys import create_api_key  # noqa: E402
from indexer.store.schema import IdentificationLog, Tree  # noqa: E402
from tests.support.postgres import start_postgres  # noqa: E402
from tests.support.server import Server  # noqa: E402

CHUNK = 2000
PAGE = 50
RUNS = 50
WARM_UP = 5
DEEP_PAGES = 3  # the deep page comes after this many pages
PAGE_TREE = 7  # the tree whose pages are timed: the 7th created


def fill(store: Store, count: int, trees: int, seed: int = 0) -> tuple[list[int], list[tuple[str, int]]]:
    """`trees` trees, then `count` log rows with their candidate rows. Returns the tree ids (in
    creation order) and the two identify keys used, as (key, id)."""
    rng = np.random.default_rng(seed)
    with store.session() as session:
        rows = [Tree(external_ref=f"sightings-tree-{t}") for t in range(1, trees + 1)]
        session.add_all(rows)
        keys = [create_api_key(session, "identify") for _ in range(2)]
        session.flush()
        tree_ids = np.array([row.id for row in rows])
        key_ids = [row.id for _, row in keys]
    for start in range(0, count, CHUNK):
        with store.session() as session:
            for i in range(start, min(count, start + CHUNK)):
                picked = tree_ids[rng.choice(trees, size=5, replace=False)]
                scores = sorted(rng.uniform(0, 60, 5), reverse=True)
                result = {"threshold": 20.0, "novel": False, "ambiguous": False, "candidates": [
                    {"tree_id": int(t), "score": float(s), "image_id": int(t) * 10} for t, s in zip(picked, scores)]}
                row = IdentificationLog(key_id=key_ids[i % 2], result=result, novel=False, latency_ms=1.0)
                session.add(row)
                session.flush()
                log_candidates(session, row)
    return tree_ids.tolist(), [(key, row.id) for key, row in keys]


def timed(store: Store, runs: int, call) -> list[float]:
    out = []
    for _ in range(runs):
        with store.sessionmaker() as session:
            start = time.perf_counter()
            call(session)
            out.append((time.perf_counter() - start) * 1000)
    return out


def report(prefix: str, count: int, kinds: dict[str, list[float]]) -> float:
    """One `<prefix> identifications=N kind=K p50_ms=.. p95_ms=..` line per kind; the worst p95."""
    worst = 0.0
    for kind, times in kinds.items():
        p50, p95 = np.percentile(times, 50), np.percentile(times, 95)
        worst = max(worst, p95)
        print(f"{prefix} identifications={count} kind={kind} p50_ms={p50:.2f} p95_ms={p95:.2f}", flush=True)
    return worst


def function_pages(tree_id: int, own_key_id: int, deep: int) -> dict:
    """Each page kind as a call of `sightings_of(session)`."""
    return {"newest": lambda s: sightings_of(s, tree_id, None, None, PAGE),
            "deep": lambda s: sightings_of(s, tree_id, None, deep, PAGE),
            "own_key": lambda s: sightings_of(s, tree_id, own_key_id, None, PAGE)}


def http_pages(client: httpx.Client, tree_id: int, admin: str, own: str) -> dict[str, tuple[dict, dict]]:
    """Each page kind as (headers, query) of GET /v1/trees/{id}/identifications; the deep page's
    cursor is the one the API hands out after `DEEP_PAGES` pages, followed as a client pages."""
    admin_headers, cursor = {"X-API-Key": admin}, None
    for _ in range(DEEP_PAGES):
        answer = client.get(f"/v1/trees/{tree_id}/identifications", headers=admin_headers,
                            params={"limit": PAGE, **({"cursor": cursor} if cursor else {})})
        answer.raise_for_status()
        cursor = answer.json()["next_cursor"]
        if cursor is None:
            raise SystemExit(f"tree {tree_id} has fewer than {DEEP_PAGES + 1} pages: fill more identifications")
    return {"newest": (admin_headers, {"limit": PAGE}),
            "deep": (admin_headers, {"limit": PAGE, "cursor": cursor}),
            "own_key": ({"X-API-Key": own}, {"limit": PAGE})}


def timed_http(client: httpx.Client, path: str, headers: dict, query: dict, runs: int) -> list[float]:
    """Milliseconds of `runs` requests, each until its body is read; any answer but 200 stops the run."""
    out = []
    for _ in range(runs):
        start = time.perf_counter()
        answer = client.get(path, headers=headers, params=query)
        out.append((time.perf_counter() - start) * 1000)
        if answer.status_code != 200:
            raise RuntimeError(f"{path} answered {answer.status_code}: {answer.text[:500]}")
    return out


def over_http(store: Store, count: int, data_dir: Path, tree_id: int, own: tuple[str, int], expected: dict,
              database_url: str | None) -> float:
    """Time the pages against a real `barkid serve` on this database (`database_url`, None: the
    data dir's own), each checked first against `expected`, the same kinds as `sightings_of`
    calls; the worst p95 (ms)."""
    with store.session() as session:
        admin = create_api_key(session, "admin", "sightings benchmark")[0]
    server = Server(data_dir, extra_env={"BARKID_DATABASE_URL": database_url} if database_url else None)
    path = f"/v1/trees/{tree_id}/identifications"
    try:
        server.start(timeout=120)
        with server.client(timeout=30) as client:
            print("readyz", client.get("/readyz").text, flush=True)
            times = {}
            for kind, (headers, query) in http_pages(client, tree_id, admin, own[0]).items():
                answer = client.get(path, headers=headers, params=query).json()
                with store.sessionmaker() as session:
                    found, _ = expected[kind](session)
                if [s["identification_id"] for s in answer["sightings"]] != [s.identification_id for s in found]:
                    raise RuntimeError(f"the {kind} page over HTTP is not the one sightings_of reads")
                timed_http(client, path, headers, query, WARM_UP)
                times[kind] = timed_http(client, path, headers, query, RUNS)
        print(json.dumps({"load_average": os.getloadavg()}), flush=True)
        return report("sightings_http", count, times)
    finally:
        server.stop()


def run(args: argparse.Namespace, url: str, data_dir: Path) -> None:
    """Fill the database at `url`, time the pages in the function, then over HTTP with `--http`."""
    store = Store(url, data_dir)
    try:
        with store.sessionmaker() as session:
            if session.scalar(select(func.count()).select_from(IdentificationLog)):
                raise SystemExit(f"{url} already holds identifications: give a fresh --work or an empty --url")
        print(json.dumps({**machine(), "database": store.engine.dialect.name, "load_average": os.getloadavg()}),
              flush=True)
        started = time.perf_counter()
        tree_ids, keys = fill(store, args.identifications, args.trees)
        print(f"filled {args.identifications} identifications in {time.perf_counter() - started:.0f} s", flush=True)
        tree_id = tree_ids[PAGE_TREE - 1]
        with store.sessionmaker() as session:
            _, deep = sightings_of(session, tree_id, None, None, PAGE * DEEP_PAGES)  # a cursor three pages down
        kinds = function_pages(tree_id, keys[1][1], deep)
        worst = report("sightings", args.identifications, {kind: timed(store, RUNS, call) for kind, call in kinds.items()})
        print(f"sightings identifications={args.identifications} page_p95_ms={worst:.2f}", flush=True)
        if args.http:
            served_url = None if url == default_database_url(data_dir.resolve()) else url
            worst = over_http(store, args.identifications, data_dir, tree_id, keys[1], kinds, served_url)
            print(f"sightings identifications={args.identifications} http_page_p95_ms={worst:.2f}")
    finally:
        store.dispose()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--identifications", type=int, default=100_000)
    parser.add_argument("--trees", type=int, default=1000)
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--url", help="a database URL (e.g. an empty PostgreSQL database) instead of SQLite in W")
    where.add_argument("--postgres", action="store_true", help="a PostgreSQL server started under W (removed after)")
    parser.add_argument("--http", action="store_true", help="also time the pages over HTTP from a real barkid serve")
    args = parser.parse_args()
    if args.trees < PAGE_TREE:
        parser.error(f"--trees must be at least {PAGE_TREE}")
    data_dir = args.work / "data" if args.http else args.work
    data_dir.mkdir(parents=True, exist_ok=True)
    if not args.postgres:
        run(args, args.url or (default_database_url(data_dir.resolve()) if args.http
                               else f"sqlite:///{(data_dir / 'sightings.sqlite').resolve()}"), data_dir)
        return
    postgres = start_postgres(args.work.resolve())
    try:
        run(args, postgres.create_database("barkid_sightings"), data_dir)
    finally:
        postgres.stop()


if __name__ == "__main__":
    main()
