"""Fault tolerance of a real `barkid serve` on 127.0.0.1: SIGKILL under mixed load, a full disk,
a damaged index file.

    .venv/bin/python benchmarks/faults.py [--kills 200] [--max-minutes 90] [--seed 0]
                                          [--work-dir TMPDIR/barkid-faults] [--out faults.json]
                                          [--skip-disk-full] [--skip-index-damage]

(a) kills: the service runs under mixed load from a few client threads — bulk zip jobs, single
    surface and photo uploads, identifies, deletes of photos, surfaces and trees — and is killed
    with SIGKILL at a random moment, `--kills` times. After every restart: `PRAGMA
    integrity_check` is ok; every write answered 2xx is there (trees, photos, bulk jobs and
    their done photos), and every delete answered 2xx is gone; no surface without photos; the
    service's readiness check (index against database) passes within 10 s of the process start;
    no orphan photo file or stray temporary file is left.
(b) disk full: the data dir on a small tmpfs (root only; skipped with the reason otherwise),
    filled to the last byte before a new photo (the photo write fails), before a photo whose
    bytes are stored already (the SQLite commit fails) and, after a WAL checkpoint, before one
    whose commit fits in the WAL (the index save fails): each answer is a 507 problem, nothing
    is added, the previous index file is intact; once the filler is removed the same photos
    enroll.
(c) index damage: the index file truncated, then one bit flipped, while the service is down:
    the next start detects it (checksum in the sidecar) and rebuilds it from the database.

The data directory comes from a synthetic forest (`indexer.synth`, 3 trees, cropped) with a
vocabulary and one key per role (`tests/support/forest.py`); the server is started and killed
by `tests/support/server.py`, the code the service tests use. `tests/app/test_faults.py` runs
the same code with ~10 kills. Prints one line per kill, the counts and a summary line; exits
1 when any check failed.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import random
import shutil
import sqlite3
import sys
import tempfile
import threading
import time
import zipfile
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.support.forest import Prepared, copy_prepared, prepare_data_dir  # noqa: E402
from tests.support.server import Server  # noqa: E402
from tests.support.tmpfs import MountRefused, fill, tmpfs  # noqa: E402

READY_LIMIT_S = 10.0
DISK_FULL_STATUS = 507
INDEX_FILE = "barkid.bow.faiss"
# One process on its data dir: nothing else writes there, so orphans are swept at once (no grace age).
SERVER_ENV = {"BARKID_JOB_POLL_SECONDS": "0.2", "BARKID_ORPHAN_GRACE_S": "0"}
# The load draws from a few dozen photos, so the same bytes go to several surfaces (one shared file).
SAME_BYTES_ELSEWHERE = {"allow_duplicate": "true"}


# ---------------------------------------------------------------------------------- database


def query(database: Path, sql: str, *args) -> list[tuple]:
    with sqlite3.connect(f"file:{database}?mode=ro", uri=True, timeout=30) as db:
        return db.execute(sql, args).fetchall()


def integrity_ok(database: Path) -> bool:
    return query(database, "PRAGMA integrity_check") == [("ok",)]


def empty_surfaces(database: Path) -> int:
    """Surfaces with no photo that no pending bulk item is about to fill."""
    return query(database, "SELECT count(*) FROM surfaces s WHERE NOT EXISTS "
                           "(SELECT 1 FROM images i WHERE i.surface_id = s.id) AND NOT EXISTS "
                           "(SELECT 1 FROM enrollment_items e WHERE e.surface_id = s.id "
                           "AND e.status IN ('queued', 'running'))")[0][0]


def left_behind(data_dir: Path, since: float) -> tuple[int, int]:
    """(photo files no row references, temporary files of writes), older than `since` (files
    written after it may belong to a write in progress)."""
    referenced = {p for row in query(data_dir / "barkid.sqlite", "SELECT path, mask_path FROM images")
                  for p in row if p}
    orphans = temporaries = 0
    for path in data_dir.rglob("*"):
        try:
            if not path.is_file() or path.stat().st_mtime >= since:
                continue
        except FileNotFoundError:
            continue
        if path.name.startswith(".") and path.name.endswith(".tmp"):
            temporaries += 1
        elif path.relative_to(data_dir).parts[0] == "images" and \
                path.relative_to(data_dir).as_posix() not in referenced:
            orphans += 1
    return orphans, temporaries


def row_identity(sha256: str, created: str) -> tuple[str, str]:
    """What tells an image row from a later one that got its id: its hash and creation time."""
    return sha256, datetime.fromisoformat(str(created)).replace(tzinfo=None).isoformat()


def file_digest(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None


# ---------------------------------------------------------------------------------- mixed load


@dataclass
class Ledger:
    """What the service acknowledged (2xx) and what may or may not have happened (in flight at a kill)."""

    trees: set[int] = field(default_factory=set)
    surfaces: dict[int, int] = field(default_factory=dict)  # surface -> tree
    images: dict[int, int] = field(default_factory=dict)  # image -> surface
    # image -> (sha256, created): ids of deleted rows are reused by SQLite, so a row is told by these
    identity: dict[int, tuple[str, str]] = field(default_factory=dict)
    jobs: set[int] = field(default_factory=set)
    deleted_images: set[int] = field(default_factory=set)
    deleted_trees: set[int] = field(default_factory=set)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def record(self, images: list[dict]) -> None:
        """Note the identity of acknowledged new image rows (an id may be one a deleted row had)."""
        for image in images:
            self.identity[image["id"]] = row_identity(image["sha256"], image["created"])
            self.deleted_images.discard(image["id"])

    def forget_surface(self, surface_id: int) -> set[int]:
        images = {i for i, s in self.images.items() if s == surface_id}
        for i in images:
            del self.images[i]
        self.surfaces.pop(surface_id, None)
        return images

    def forget_tree(self, tree_id: int) -> set[int]:
        images: set[int] = set()
        for s in [s for s, t in self.surfaces.items() if t == tree_id]:
            images |= self.forget_surface(s)
        self.trees.discard(tree_id)
        return images


class Load:
    """Client threads sending a random mix of writes, reads and deletes until stopped."""

    WEIGHTS = {"surface": 0.3, "add_image": 0.2, "bulk": 0.1, "identify": 0.25,
               "delete_image": 0.06, "delete_surface": 0.05, "delete_tree": 0.04}
    KEEP = 8  # deletes only while at least this many acknowledged photos are left

    def __init__(self, server: Server, prepared: Prepared, photos: list[Path], ledger: Ledger,
                 rng: random.Random, tag: str, threads: int = 3) -> None:
        self.server, self.keys, self.photos, self.ledger = server, prepared.keys, photos, ledger
        self.rng = rng
        self.tag = tag
        self.threads = threads
        self.stop = threading.Event()
        self.counter = 0
        self.requests = 0
        self.statuses: dict[int, int] = {}
        self.server_errors: list[str] = []
        self._workers: list[threading.Thread] = []

    def start(self) -> None:
        self.stop.clear()
        self._workers = [threading.Thread(target=self._run, args=(random.Random(self.rng.random()),), daemon=True)
                         for _ in range(self.threads)]
        for worker in self._workers:
            worker.start()

    def join(self) -> None:
        self.stop.set()
        for worker in self._workers:
            worker.join(60)

    def _next(self) -> int:
        with self.ledger.lock:
            self.counter += 1
            return self.counter

    def _run(self, rng: random.Random) -> None:
        ops, weights = zip(*self.WEIGHTS.items())
        with self.server.client(self.keys.admin, timeout=30) as admin, \
                self.server.client(self.keys.enroll, timeout=30) as enroll:
            while not self.stop.is_set():
                op = rng.choices(ops, weights)[0]
                try:
                    status, detail = getattr(self, "_" + op)(rng, enroll, admin)
                except httpx.TransportError:
                    continue  # killed meanwhile: the write may or may not have happened
                if status == 0:  # nothing to act on yet
                    time.sleep(0.02)
                    continue
                with self.ledger.lock:
                    self.requests += 1
                    self.statuses[status] = self.statuses.get(status, 0) + 1
                    if status >= 500 and status not in (503, DISK_FULL_STATUS):
                        self.server_errors.append(f"{op}: {status} {detail[:200]}")

    def _files(self, rng: random.Random, n: int) -> list[tuple[str, tuple[str, bytes, str]]]:
        return [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in rng.sample(self.photos, n)]

    def _surface(self, rng, enroll, admin):
        answer = enroll.post("/v1/trees", json={"external_ref": f"{self.tag}-tree-{self._next()}"})
        if answer.status_code != 201:
            return answer.status_code, answer.text
        tree_id = answer.json()["id"]
        with self.ledger.lock:
            self.ledger.trees.add(tree_id)
        answer = enroll.post(f"/v1/trees/{tree_id}/surfaces", files=self._files(rng, rng.randint(1, 2)),
                             params=SAME_BYTES_ELSEWHERE)
        if answer.status_code == 201:
            body = answer.json()
            with self.ledger.lock:
                if tree_id in self.ledger.trees:
                    self.ledger.surfaces[body["id"]] = tree_id
                    self.ledger.images.update({i["id"]: body["id"] for i in body["images"]})
                    self.ledger.record(body["images"])
        return answer.status_code, answer.text

    def _add_image(self, rng, enroll, admin):
        with self.ledger.lock:
            if not self.ledger.surfaces:
                return 0, ""
            surface_id = rng.choice(sorted(self.ledger.surfaces))
        answer = enroll.post(f"/v1/surfaces/{surface_id}/images", files=self._files(rng, 1),
                             params=SAME_BYTES_ELSEWHERE)
        if answer.status_code == 201:
            with self.ledger.lock:
                if surface_id in self.ledger.surfaces:
                    images = answer.json()["images"]
                    self.ledger.images.update({i["id"]: surface_id for i in images})
                    self.ledger.record(images)
        return answer.status_code, answer.text

    def _bulk(self, rng, enroll, admin):
        buffer = io.BytesIO()
        label = f"{self.tag}-bulk-{self._next()}_frame-1"
        with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as archive:
            for p in rng.sample(self.photos, rng.randint(2, 3)):
                archive.write(p, f"{label}/{p.name}")
        answer = enroll.post("/v1/enrollments", files={"archive": ("bulk.zip", buffer.getvalue(), "application/zip")})
        if answer.status_code == 202:
            with self.ledger.lock:
                self.ledger.jobs.add(answer.json()["id"])
        return answer.status_code, answer.text

    def _identify(self, rng, enroll, admin):
        photo = rng.choice(self.photos)
        answer = enroll.post("/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")})
        return answer.status_code, answer.text

    def _delete(self, admin, path: str, forget) -> tuple[int, str]:
        """DELETE `path`; `forget()` (under the lock) drops what it removes from the ledger first,
        so a delete in flight at the kill is neither expected present nor expected gone."""
        with self.ledger.lock:
            gone = forget()
        answer = admin.delete(path)
        if answer.status_code in (200, 404):
            with self.ledger.lock:
                self.ledger.deleted_images |= gone
        return answer.status_code, answer.text

    def _delete_image(self, rng, enroll, admin):
        with self.ledger.lock:
            if not self.ledger.images or len(self.ledger.images) < self.KEEP:
                return 0, ""
            image_id = rng.choice(sorted(self.ledger.images))
        return self._delete(admin, f"/v1/images/{image_id}",
                            lambda: {image_id} if self.ledger.images.pop(image_id, None) is not None else set())

    def _delete_surface(self, rng, enroll, admin):
        with self.ledger.lock:
            if not self.ledger.surfaces or len(self.ledger.images) < self.KEEP:
                return 0, ""
            surface_id = rng.choice(sorted(self.ledger.surfaces))
        return self._delete(admin, f"/v1/surfaces/{surface_id}", lambda: self.ledger.forget_surface(surface_id))

    def _delete_tree(self, rng, enroll, admin):
        with self.ledger.lock:
            if not self.ledger.trees or len(self.ledger.images) < self.KEEP:
                return 0, ""
            tree_id = rng.choice(sorted(self.ledger.trees))

        def forget() -> set[int]:
            self.ledger.deleted_trees.add(tree_id)
            return self.ledger.forget_tree(tree_id)

        status, text = self._delete(admin, f"/v1/trees/{tree_id}", forget)
        return status, text


# ---------------------------------------------------------------------------------- (a) kills


@dataclass
class KillReport:
    kills: int = 0
    requests: int = 0
    statuses: dict[int, int] = field(default_factory=dict)
    integrity_failures: int = 0
    acknowledged_missing: int = 0
    deleted_but_present: int = 0
    empty_surfaces: int = 0
    not_ready: int = 0
    ready_max_s: float = 0.0
    ready_p50_s: float = 0.0
    orphan_files: int = 0
    temporary_files: int = 0
    server_errors: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    final_images: int = 0
    final_jobs: int = 0

    @property
    def ok(self) -> bool:
        return not (self.integrity_failures or self.acknowledged_missing or self.deleted_but_present
                    or self.empty_surfaces or self.not_ready or self.orphan_files or self.temporary_files
                    or self.server_errors or self.ready_max_s > READY_LIMIT_S)


def restart_and_check(server: Server, prepared: Prepared, ledger: Ledger, report: KillReport,
                      ready_times: list[float]) -> None:
    """Start the service, wait for readiness and run every after-crash check."""
    database = server.database
    started = time.time()
    t0 = time.monotonic()
    server.start(timeout=120)
    ready = None
    with server.client(prepared.keys.identify, timeout=30) as client:
        while time.monotonic() - t0 < 60:
            answer = client.get("/readyz")
            if answer.status_code == 200 and answer.json()["checks"].get("index"):
                ready = time.monotonic() - t0
                break
            time.sleep(0.05)
    if ready is None:
        report.not_ready += 1
        report.problems.append(f"kill {report.kills}: not ready in 60 s: {answer.text[:300]}")
    else:
        ready_times.append(ready)
    if not integrity_ok(database):
        report.integrity_failures += 1
        report.problems.append(f"kill {report.kills}: integrity_check failed")
    images = {r[0]: row_identity(r[1], r[2]) for r in query(database, "SELECT id, sha256, created FROM images")}
    trees = {r[0] for r in query(database, "SELECT id FROM trees")}
    jobs = {r[0] for r in query(database, "SELECT id FROM enrollment_jobs")}
    done_lost = query(database, "SELECT count(*) FROM enrollment_items e WHERE e.status = 'done' AND "
                                "NOT EXISTS (SELECT 1 FROM images i WHERE i.id = e.image_id)")[0][0]
    with ledger.lock:
        lost = sorted(i for i in ledger.images if images.get(i) != ledger.identity[i])
        missing = len(lost) + len(ledger.trees - trees) + len(ledger.jobs - jobs) + done_lost
        undone = sorted(i for i in ledger.deleted_images if images.get(i) == ledger.identity.get(i))
        resurrected = len(undone)
    if missing:
        report.problems.append(f"kill {report.kills}: {missing} acknowledged writes missing "
                               f"(images {lost[:10]}, "
                               f"trees {sorted(ledger.trees - trees)[:10]}, jobs {sorted(ledger.jobs - jobs)[:10]}, "
                               f"done items without image {done_lost})")
    if resurrected:
        report.problems.append(f"kill {report.kills}: {resurrected} acknowledged deletes undone: images {undone[:10]}")
    report.acknowledged_missing += missing
    report.deleted_but_present += resurrected
    empty = empty_surfaces(database)
    if empty:
        report.problems.append(f"kill {report.kills}: {empty} surfaces without photos")
    report.empty_surfaces += empty
    orphans, temporaries = left_behind(server.data_dir, started)
    if orphans or temporaries:
        report.problems.append(f"kill {report.kills}: {orphans} orphan photo files, {temporaries} temporary files")
    report.orphan_files += orphans
    report.temporary_files += temporaries


def run_kills(server: Server, prepared: Prepared, photos: list[Path], kills: int, *, seed: int = 0,
              max_seconds: float = float("inf"), load_seconds: tuple[float, float] = (1.0, 6.0),
              progress=print) -> KillReport:
    """`kills` SIGKILLs of the service at random moments of a mixed load, each followed by a
    restart and the checks (stops early after `max_seconds`)."""
    rng = random.Random(seed)
    ledger = Ledger()
    report = KillReport()
    ready_times: list[float] = []
    load = Load(server, prepared, photos, ledger, rng, tag=f"F{seed}")
    began = time.monotonic()
    restart_and_check(server, prepared, ledger, report, ready_times)
    while report.kills < kills and time.monotonic() - began < max_seconds:
        load.start()
        pause = rng.uniform(*load_seconds)
        time.sleep(pause)
        server.kill()
        load.join()
        report.kills += 1
        problems_before = len(report.problems)
        restart_and_check(server, prepared, ledger, report, ready_times)
        with ledger.lock:
            state = f"{len(ledger.images)} photos, {len(ledger.trees)} trees, {len(ledger.jobs)} jobs acknowledged"
        verdict = "ok" if len(report.problems) == problems_before else "; ".join(report.problems[problems_before:])
        progress(f"kill {report.kills}/{kills} after {pause:.1f} s of load, ready in "
                 f"{ready_times[-1] if ready_times else float('nan'):.1f} s, {load.requests} answers, "
                 f"{state}: {verdict}")
    # Let the bulk jobs finish, then a last look.
    with server.client(prepared.keys.enroll, timeout=30) as client:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and query(server.database, "SELECT count(*) FROM enrollment_jobs "
                                                                      "WHERE status IN ('queued', 'running')")[0][0]:
            time.sleep(0.5)
        client.get("/readyz")
    server.stop()
    report.requests = load.requests
    report.statuses = dict(sorted(load.statuses.items()))
    report.server_errors = load.server_errors[:20]
    report.final_images = query(server.database, "SELECT count(*) FROM images")[0][0]
    report.final_jobs = query(server.database, "SELECT count(*) FROM enrollment_jobs")[0][0]
    if ready_times:
        ordered = sorted(ready_times)
        report.ready_max_s = round(ordered[-1], 2)
        report.ready_p50_s = round(ordered[len(ordered) // 2], 2)
    return report


# ---------------------------------------------------------------------------------- (b) disk full


def checkpoint_wal(database: Path) -> None:
    """Checkpoint the WAL and make the next writer restart it from its start (the file keeps its
    size, so the next commits need no new disk blocks)."""
    with sqlite3.connect(database, timeout=30) as db:
        db.execute("PRAGMA wal_checkpoint(RESTART)").fetchall()


@dataclass
class DiskFullReport:
    skipped: str | None = None
    cases: list[dict] = field(default_factory=list)
    after_freeing: dict[str, int] = field(default_factory=dict)
    identify_while_full: int | None = None
    index_consistent_after: bool = False
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.skipped is None and not self.problems and self.index_consistent_after \
            and len(self.cases) == 3 and all(c["status"] == DISK_FULL_STATUS for c in self.cases)


def data_state(data_dir: Path) -> dict:
    """What a refused write must not change: row counts, stored photo files, the index file."""
    database = data_dir / "barkid.sqlite"
    counts = {t: query(database, f"SELECT count(*) FROM {t}")[0][0]
              for t in ("trees", "surfaces", "images", "signatures")}
    files = sorted(p.relative_to(data_dir).as_posix() for p in (data_dir / "images").rglob("*") if p.is_file()) \
        if (data_dir / "images").exists() else []
    return {"rows": counts, "files": files, "index": file_digest(data_dir / INDEX_FILE),
            "temporaries": sorted(p.name for p in data_dir.rglob(".*.tmp"))}


def run_disk_full(template: Prepared, photos: list[Path], work: Path, size: str = "24m",
                  progress=print) -> DiskFullReport:
    """(b): three writes on a full tmpfs, each refused with 507 and leaving nothing; all succeed
    once space is freed."""
    report = DiskFullReport()
    mount = work / "tmpfs"
    try:
        with tmpfs(mount, size) as root:
            prepared = copy_prepared(template, root / "data")
            server = Server(prepared.data_dir, SERVER_ENV)
            try:
                _disk_full_cases(server, prepared, photos, report, progress)
            finally:
                server.stop()
    except MountRefused as refused:
        report.skipped = str(refused)
    return report


def _disk_full_cases(server: Server, prepared: Prepared, photos: list[Path], report: DiskFullReport,
                     progress) -> None:
    data_dir = prepared.data_dir
    server.start(timeout=120)
    first, second, new_photo, spare = photos[0], photos[1], photos[2], photos[3]

    def upload(client, path: str, *files: Path) -> httpx.Response:
        return client.post(path, files=[("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in files],
                           params=SAME_BYTES_ELSEWHERE)

    with server.client(prepared.keys.enroll, timeout=60) as client:
        tree = client.post("/v1/trees", json={"external_ref": "FULL-tree-1"}).json()["id"]
        other_tree = client.post("/v1/trees", json={"external_ref": "FULL-tree-2"}).json()["id"]
        enrolled = upload(client, f"/v1/trees/{tree}/surfaces", first, second, spare)
        assert enrolled.status_code == 201, enrolled.text
        surface = enrolled.json()["id"]
        # A second surface holding one photo, so that later photos can be added to an existing one.
        other = upload(client, f"/v1/trees/{other_tree}/surfaces", spare)
        assert other.status_code == 201, other.text
        other_surface = other.json()["id"]

        def refused(case: str, path: str, photo: Path, prepare=None) -> None:
            if prepare is not None:
                prepare()
            filler = fill(data_dir.parent)
            before = data_state(data_dir)
            answer = upload(client, path, photo)
            after = data_state(data_dir)
            if case == "photo write":
                report.identify_while_full = client.post(
                    "/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")}).status_code
            filler.unlink()
            body = answer.json() if answer.headers.get("content-type", "").endswith("json") else {}
            entry = {"case": case, "status": answer.status_code,
                     "content_type": answer.headers.get("content-type"),
                     "detail": body.get("detail", body.get("message", answer.text[:200])),
                     "rows_unchanged": before["rows"] == after["rows"],
                     "files_unchanged": before["files"] == after["files"],
                     "index_intact": before["index"] == after["index"] and before["index"] is not None,
                     "temporary_files": len(after["temporaries"])}
            report.cases.append(entry)
            progress(f"disk full, {case}: {entry}")
            if answer.status_code != DISK_FULL_STATUS or "problem+json" not in (entry["content_type"] or ""):
                report.problems.append(f"{case}: answered {answer.status_code} {entry['content_type']}")
            for check in ("rows_unchanged", "files_unchanged", "index_intact"):
                if not entry[check]:
                    report.problems.append(f"{case}: not {check.replace('_', ' ')}")
            if entry["temporary_files"]:
                report.problems.append(f"{case}: {entry['temporary_files']} temporary files left")

        # 1. a new photo: its file cannot be written.
        refused("photo write", f"/v1/surfaces/{surface}/images", new_photo)
        # 2. bytes stored already (no file to write), the WAL must grow: the commit fails.
        refused("database commit", f"/v1/surfaces/{other_surface}/images", first)
        # 3. bytes stored already, the WAL rewound: the commit fits, the index save fails.
        refused("index save", f"/v1/surfaces/{other_surface}/images", second,
                prepare=lambda: checkpoint_wal(server.database))

        # Space freed: the same writes go through.
        for name, path, photo in (("photo write", f"/v1/surfaces/{surface}/images", new_photo),
                                  ("database commit", f"/v1/surfaces/{other_surface}/images", first),
                                  ("index save", f"/v1/surfaces/{other_surface}/images", second)):
            report.after_freeing[name] = upload(client, path, photo).status_code
            if report.after_freeing[name] != 201:
                report.problems.append(f"after freeing space, {name} answered {report.after_freeing[name]}")
        if report.identify_while_full not in (200, DISK_FULL_STATUS):
            report.problems.append(f"identify on a full disk answered {report.identify_while_full}")
        ready = client.get("/readyz")
        report.index_consistent_after = ready.status_code == 200 and ready.json()["checks"]["index"]
    server.stop()
    report.index_consistent_after = report.index_consistent_after and _index_matches(data_dir)


def _index_matches(data_dir: Path) -> bool:
    from indexer.store.bow_index import BowIndex, IndexCorrupt

    try:
        index = BowIndex.load(data_dir / INDEX_FILE)
    except (FileNotFoundError, IndexCorrupt):
        return False
    ids = {r[0] for r in query(data_dir / "barkid.sqlite", "SELECT image_id FROM signatures")}
    generation = int(query(data_dir / "barkid.sqlite",
                           "SELECT value FROM settings WHERE key = 'index_generation'")[0][0])
    return index.ids() == ids and index.generation == generation


# ---------------------------------------------------------------------------------- (c) index damage


@dataclass
class IndexDamageReport:
    cases: list[dict] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return len(self.cases) == 2 and all(c["rebuilt"] and c["ready"] and c["top_tree_right"] for c in self.cases)


def run_index_damage(template: Prepared, photos: list[Path], query_photo: Path, work: Path,
                     progress=print) -> IndexDamageReport:
    """(c): truncate, then bit-flip the index file while the service is down; each start must
    rebuild it from the database and identify as before."""
    report = IndexDamageReport()
    prepared = copy_prepared(template, work / "damage" / "data")
    server = Server(prepared.data_dir, SERVER_ENV)
    index_file = prepared.data_dir / INDEX_FILE
    try:
        server.start(timeout=120)
        with server.client(prepared.keys.enroll, timeout=60) as client:
            tree = client.post("/v1/trees", json={"external_ref": "DAMAGE-tree-1"}).json()["id"]
            created = client.post(f"/v1/trees/{tree}/surfaces",
                                  files=[("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos])
            assert created.status_code == 201, created.text
        server.stop()
        for case in ("truncated", "bit flipped"):
            data = bytearray(index_file.read_bytes())
            if case == "truncated":
                damaged = bytes(data[: len(data) // 2])
            else:
                data[len(data) * 2 // 3] ^= 0x10
                damaged = bytes(data)
            index_file.write_bytes(damaged)
            server.start(timeout=120)
            with server.client(prepared.keys.identify, timeout=60) as client:
                ready = client.get("/readyz")
                answer = client.post("/v1/identify", files={"photo": (query_photo.name, query_photo.read_bytes(),
                                                                      "image/jpeg")})
            server.stop()
            best = answer.json().get("candidates", [{}])[0] if answer.status_code == 200 else {}
            entry = {"case": case, "rebuilt": index_file.read_bytes() != damaged and _index_matches(prepared.data_dir),
                     "ready": ready.status_code == 200, "top_tree_right": best.get("external_ref") == "DAMAGE-tree-1"}
            report.cases.append(entry)
            progress(f"index damage, {case}: {entry}")
    finally:
        server.stop()
    return report


# ---------------------------------------------------------------------------------- standalone


def make_forest(work: Path) -> tuple[Prepared, dict[str, list[Path]]]:
    """A synthetic forest cropped to its bark, and a data dir with a vocabulary trained on one
    surface per tree (the other surfaces' photos are the load's uploads)."""
    from indexer.pipeline.photos import crop_synth_dataset
    from indexer.synth import SynthConf
    from indexer.synth import main as synth

    crops = work / "crops"
    if not crops.exists():
        dataset = synth(SynthConf(trees=3, seed=7, distractors=0, size=(1600, 1200), workers=2, progress=False),
                        work / "dataset")
        crop_synth_dataset(dataset, crops, progress=False)
    surfaces = {p.name: sorted(p.glob("*.jpg")) for p in sorted(crops.iterdir()) if p.is_dir()}
    vocabulary_surfaces = [s for s in surfaces if s.endswith("_frame-2")]
    template = work / "template"
    if template.exists():
        shutil.rmtree(template)
    prepared = prepare_data_dir(template / "data", [crops / s for s in vocabulary_surfaces], 128)
    return prepared, {s: p for s, p in surfaces.items() if s not in vocabulary_surfaces}


def summary_line(kills: KillReport, full: DiskFullReport | None, damage: IndexDamageReport | None) -> str:
    parts = [f"kills {kills.kills}: integrity failures {kills.integrity_failures}, acknowledged-but-missing "
             f"{kills.acknowledged_missing}, deletes undone {kills.deleted_but_present}, empty surfaces "
             f"{kills.empty_surfaces}, not ready {kills.not_ready}, ready p50 {kills.ready_p50_s} s / max "
             f"{kills.ready_max_s} s, orphan files {kills.orphan_files}, temporary files {kills.temporary_files}, "
             f"5xx other than 503/507 {len(kills.server_errors)}"]
    if full is not None:
        parts.append(f"disk full: skipped ({full.skipped})" if full.skipped else
                     f"disk full: {sum(c['status'] == DISK_FULL_STATUS for c in full.cases)}/{len(full.cases)} "
                     f"answered 507, writes after freeing {list(full.after_freeing.values())}, "
                     f"problems {len(full.problems)}")
    if damage is not None:
        parts.append(f"index damage: {sum(c['rebuilt'] and c['ready'] for c in damage.cases)}/{len(damage.cases)} "
                     "rebuilt")
    ok = kills.ok and (full is None or full.ok or full.skipped is not None) and (damage is None or damage.ok)
    return ("PASS " if ok else "FAIL ") + " | ".join(parts)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=200)
    parser.add_argument("--max-minutes", type=float, default=90.0, help="stop the kill loop after this long")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work-dir", type=Path, default=Path(tempfile.gettempdir()) / "barkid-faults")
    parser.add_argument("--out", type=Path, default=None, help="write the report as JSON here")
    parser.add_argument("--skip-disk-full", action="store_true")
    parser.add_argument("--skip-index-damage", action="store_true")
    args = parser.parse_args()
    work = args.work_dir
    work.mkdir(parents=True, exist_ok=True)
    print(f"preparing the forest under {work} ...", flush=True)
    template, surfaces = make_forest(work)
    photos = [p for ps in surfaces.values() for p in ps]
    progress = lambda line: print(line, flush=True)  # noqa: E731

    damage = None if args.skip_index_damage else run_index_damage(
        template, photos[:4], photos[4], work, progress)
    full = None if args.skip_disk_full else run_disk_full(template, photos, work, progress=progress)
    kill_dir = work / "kills"
    if kill_dir.exists():
        shutil.rmtree(kill_dir)
    prepared = copy_prepared(template, kill_dir / "data")
    server = Server(prepared.data_dir, SERVER_ENV)
    try:
        kills = run_kills(server, prepared, photos, args.kills, seed=args.seed,
                          max_seconds=args.max_minutes * 60, progress=progress)
    finally:
        server.stop()
    result = {"command": " ".join(sys.argv), "cpus": os.cpu_count(), "load_average": os.getloadavg(),
              "kills": {**asdict(kills), "ok": kills.ok},
              "disk_full": None if full is None else {**asdict(full), "ok": full.ok},
              "index_damage": None if damage is None else {**asdict(damage), "ok": damage.ok}}
    print(json.dumps(result, indent=1, default=str))
    line = summary_line(kills, full, damage)
    print(line, flush=True)
    if args.out:
        args.out.write_text(json.dumps({**result, "summary": line}, indent=1, default=str))
    return 0 if line.startswith("PASS") else 1


if __name__ == "__main__":
    raise SystemExit(main())
