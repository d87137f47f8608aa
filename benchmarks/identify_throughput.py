"""Identify throughput of one and of two `barkid serve` processes on one PostgreSQL database:
closed-loop clients over HTTP on 127.0.0.1, each sending its next photo as soon as the last was
answered, for a fixed time per configuration.

    BARKID_DATA_ROOT=... .venv/bin/python benchmarks/identify_throughput.py \\
        --source $BARKID_DATA_ROOT/registry-10k/data --gallery $BARKID_DATA_ROOT/registry \\
        --work W [--photos 1000] [--clients 4] [--seconds 60] [--processes 1,2,1]

The gallery is real: the rows (trees, surfaces, photos, signatures, BoW vectors, vocabulary) of
the registry's test surfaces and of filler surfaces up to `--photos` photos, copied from the
enrolled registry (`benchmarks/registry.py`'s data dir, SQLite) into a database of a throwaway
PostgreSQL server started here (`tests/support/postgres.py`). The queries are the side-lit photos
of those test surfaces (their front-lit ones are enrolled), as rendered, not upscaled. Each
process serves SIFT (`BARKID_DESCRIPTOR=sift`) with its own FAISS indexes, built from the
database at its start; the clients are spread over the processes in turn.

Per configuration, in the order of `--processes` (1,2,1: the one-process figure before and after,
so that a change of the machine's background load shows): identifications answered 200 per
second, p50 / p95 of their latency, the other answers by status, and the load average before and
after. Last line: `throughput photos=N one_per_s=X two_per_s=Y ratio=R` (R = two / one, one the
mean of the one-process runs).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
from sqlalchemy import func, select, text

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.keys_cli import create_key  # noqa: E402
from app.settings import Settings  # noqa: E402
from benchmarks.registry import machine  # noqa: E402
from indexer.pipeline.registry_gallery import load_plan, photo_path, surface_entry, surface_name  # noqa: E402
from indexer.store.database import default_database_url, make_engine, upgrade_database  # noqa: E402
from indexer.store.schema import (  # noqa: E402
    ApiKey,
    Base,
    ImageRecord,
    Setting,
    SignatureBow,
    SignatureRecord,
    Surface,
    Tree,
)
from tests.support.postgres import start_postgres  # noqa: E402
from tests.support.server import Server  # noqa: E402

# Tables copied whole (small); the gallery's tables are copied for the chosen surfaces only, the
# logs and queues not at all.
WHOLE = ("vocabularies", "models", "settings")


def chosen_surfaces(source_url: str, gallery: Path, photos: int) -> tuple[list[int], list[Path]]:
    """(surface ids, query photos): every test surface of the registry, then filler surfaces in id
    order until about `photos` enrolled photos."""
    plan = load_plan(gallery)
    ranges = plan.role_ranges()
    tests = list(ranges["test"])
    labels = {f"{surface_name(i)}_frame-1" for i in tests}
    queries = [photo_path(gallery, i, shot) for i in tests for shot in surface_entry(gallery, i)["queries"]]
    engine = make_engine(source_url)
    with engine.connect() as db:
        counts = db.execute(select(Surface.id, Surface.label, func.count(ImageRecord.id))
                            .join(ImageRecord, ImageRecord.surface_id == Surface.id)
                            .group_by(Surface.id, Surface.label).order_by(Surface.id)).all()
    engine.dispose()
    chosen = [s for s, label, _ in counts if label in labels]
    total = sum(n for s, _, n in counts if s in set(chosen))
    for surface_id, label, n in counts:
        if total >= photos:
            break
        if label not in labels:
            chosen.append(surface_id)
            total += n
    return chosen, queries


def copy_gallery(source_url: str, target_url: str, surface_ids: list[int]) -> int:
    """Copy the rows of `surface_ids` (with their trees, photos, signatures and BoW vectors) and
    the vocabulary and settings into `target_url` (migrated first); the number of photos."""
    upgrade_database(target_url)
    source, target = make_engine(source_url), make_engine(target_url)
    try:
        with source.connect() as reading, target.begin() as writing:
            surfaces = [dict(r._mapping) for r in reading.execute(select(Surface.__table__).where(
                Surface.id.in_(surface_ids)))]
            trees = sorted({s["tree_id"] for s in surfaces})
            images = [dict(r._mapping) for r in reading.execute(select(ImageRecord.__table__).where(
                ImageRecord.surface_id.in_(surface_ids)))]
            image_ids = [i["id"] for i in images]
            wanted = {
                "trees": select(Tree.__table__).where(Tree.id.in_(trees)),
                "signatures": select(SignatureRecord.__table__).where(SignatureRecord.image_id.in_(image_ids)),
                "signature_bows": select(SignatureBow.__table__).join(
                    SignatureRecord, SignatureRecord.id == SignatureBow.signature_id).where(
                    SignatureRecord.image_id.in_(image_ids)),
            }
            for table in Base.metadata.sorted_tables:
                if table.name == "surfaces":
                    rows = surfaces
                elif table.name == "images":
                    rows = images
                elif table.name in wanted:
                    rows = [dict(r._mapping) for r in reading.execute(wanted[table.name])]
                elif table.name in WHOLE:
                    rows = [dict(r._mapping) for r in reading.execute(select(table))]
                else:
                    continue
                for start in range(0, len(rows), 200):
                    writing.execute(table.insert(), rows[start:start + 200])
                if "id" in table.c:
                    top = writing.execute(select(func.max(table.c.id))).scalar_one()
                    writing.execute(text("SELECT setval(pg_get_serial_sequence(:t, 'id'), :n, :called)"),
                                    {"t": table.name, "n": top or 1, "called": top is not None})
            writing.execute(Setting.__table__.delete().where(Setting.key == "index_generation"))
            writing.execute(ApiKey.__table__.delete())
        return len(images)
    finally:
        source.dispose()
        target.dispose()


def closed_loop(servers: list[Server], key: str, photos: list[bytes], clients: int, seconds: float) -> dict:
    """`clients` threads, client i on server i mod n, each sending its next photo as soon as the
    last was answered, until `seconds` have passed; latencies of the 200s and counts by status."""
    latencies: list[float] = []
    statuses: dict[int, int] = {}
    lock = threading.Lock()
    deadline = time.monotonic() + seconds

    def run(i: int) -> None:
        with httpx.Client(base_url=servers[i % len(servers)].url, headers={"X-API-Key": key}, timeout=120) as client:
            n = i
            while time.monotonic() < deadline:
                data = photos[n % len(photos)]
                n += clients
                began = time.perf_counter()
                answer = client.post("/v1/identify", files={"photo": ("query.jpg", data, "image/jpeg")})
                took = time.perf_counter() - began
                with lock:
                    statuses[answer.status_code] = statuses.get(answer.status_code, 0) + 1
                    if answer.status_code == 200:
                        latencies.append(took)

    began = time.monotonic()
    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    wall = time.monotonic() - began  # the last answers come after the deadline
    ms = np.asarray(latencies) * 1000
    return {"identifications": len(latencies), "wall_s": round(wall, 2), "per_s": len(latencies) / wall,
            "p50_ms": float(np.percentile(ms, 50)) if len(ms) else None,
            "p95_ms": float(np.percentile(ms, 95)) if len(ms) else None, "statuses": statuses}


def measure(data_dir: Path, url: str, key: str, photos: list[bytes], processes: int, clients: int,
            seconds: float) -> dict:
    """Start `processes` servers on the database, warm each, then the closed loop."""
    env = {"BARKID_DATABASE_URL": url, "BARKID_DESCRIPTOR": "sift", "BARKID_ORPHAN_GRACE_S": "3600"}
    servers = [Server(data_dir, extra_env=env) for _ in range(processes)]
    try:
        for server in servers:
            server.start(timeout=600)
            with server.client(key, timeout=120) as client:
                for data in photos[:2]:  # first queries open the model and load the caches
                    answer = client.post("/v1/identify", files={"photo": ("warm.jpg", data, "image/jpeg")})
                    assert answer.status_code == 200, answer.text
        load_before = os.getloadavg()
        result = closed_loop(servers, key, photos, clients, seconds)
        result |= {"processes": processes, "clients": clients, "load_before": load_before,
                   "load_after": os.getloadavg()}
    finally:
        for server in servers:
            server.stop()
    return result


def named_root(value: object) -> str:
    """An argument as text, a path under $BARKID_DATA_ROOT written under that name."""
    root = os.environ.get("BARKID_DATA_ROOT")
    text = str(value)
    return "$BARKID_DATA_ROOT" + text[len(root.rstrip("/")):] if root and text.startswith(root.rstrip("/")) else text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", type=Path, required=True, help="the enrolled registry's data dir (SQLite)")
    parser.add_argument("--gallery", type=Path, required=True, help="the rendered registry (manifest.json)")
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--photos", type=int, default=1000)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--processes", default="1,2,1")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    print(json.dumps(machine()), flush=True)
    postgres = start_postgres(args.work)
    try:
        url = postgres.create_database("barkid_throughput")
        source_url = default_database_url(args.source)
        surfaces, queries = chosen_surfaces(source_url, args.gallery, args.photos)
        enrolled = copy_gallery(source_url, url, surfaces)
        data_dir = args.work / "data"
        if data_dir.exists():
            shutil.rmtree(data_dir)
        data_dir.mkdir(mode=0o700)
        if (args.source / "vocabularies").is_dir():
            shutil.copytree(args.source / "vocabularies", data_dir / "vocabularies")
        key = create_key(Settings(data_dir=data_dir, database_url=url), "identify", "throughput")
        photos = [p.read_bytes() for p in queries]
        print(f"throughput gallery photos={enrolled} surfaces={len(surfaces)} queries={len(photos)}", flush=True)
        runs = []
        for n in (int(p) for p in args.processes.split(",")):
            run = measure(data_dir, url, key, photos, n, args.clients, args.seconds)
            runs.append(run)
            print(f"throughput processes={n} clients={args.clients} seconds={args.seconds:g} "
                  f"identifications={run['identifications']} per_s={run['per_s']:.2f} p50_ms={run['p50_ms']:.0f} "
                  f"p95_ms={run['p95_ms']:.0f} statuses={json.dumps(run['statuses'])} "
                  f"load={run['load_before'][0]:.1f}->{run['load_after'][0]:.1f}", flush=True)
    finally:
        postgres.stop()
    (args.work / "throughput.json").write_text(json.dumps(
        {"machine": machine(), "photos": enrolled, "args": {k: named_root(v) for k, v in vars(args).items()},
         "runs": runs}, indent=2))
    one = [r["per_s"] for r in runs if r["processes"] == 1]
    two = [r["per_s"] for r in runs if r["processes"] == 2]
    if one and two:
        print(f"throughput photos={enrolled} one_per_s={np.mean(one):.2f} two_per_s={np.mean(two):.2f} "
              f"ratio={np.mean(two) / np.mean(one):.2f}")


if __name__ == "__main__":
    main()
