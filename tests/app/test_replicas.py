"""Three `barkid serve` processes (three real uvicorns) on one real PostgreSQL database and one data
dir: bulk jobs posted to all three at once are each worked by one process at a time (the job
lease); the process working one is SIGKILLed in the middle and another takes the job over once the
lease runs out and finishes it, every photo enrolled once; trees created on all three at once are
all stored, and ids only grow, across a delete too."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor

import pytest

from tests.app.conftest import ENROLLED, Server, database_env, photos_of, query_rows
from tests.support.server import wait_until

pytestmark = pytest.mark.parametrize("database_engine", ["postgres"], indirect=True, scope="module")

LEASE_S = 3  # short, so the takeover comes soon after the kill
PHOTOS_PER_JOB = 4


@pytest.fixture(scope="module")
def replicas(prepared, service_database_url):
    env = {**database_env(service_database_url), "BARKID_JOB_LEASE_SECONDS": str(LEASE_S)}
    three = [Server(prepared.data_dir, extra_env=env) for _ in range(3)]
    with ThreadPoolExecutor(3) as pool:
        list(pool.map(lambda s: s.start(timeout=150), three))
    yield three
    for server in three:
        server.stop()


def bulk_job(server: Server, key: str, crops, surface: str) -> int:
    files = [("photos", (f"{surface}/{p.name}", p.read_bytes(), "image/jpeg"))
             for p in photos_of(crops, surface)[:PHOTOS_PER_JOB]]
    with server.client(key) as client:
        answer = client.post("/v1/enrollments", files=files)
    assert answer.status_code == 202, answer.text
    return answer.json()["id"]


def jobs(database: str, job_ids: list[int]) -> dict[int, tuple[str, str | None, dict]]:
    """job id -> (status, lease owner, params)."""
    rows = query_rows(database, "SELECT id, status, lease_owner, params FROM enrollment_jobs")
    return {i: (s, o, p if isinstance(p, dict) else json.loads(p)) for i, s, o, p in rows if i in job_ids}


def test_jobs_are_worked_once_and_a_killed_processs_job_is_finished_by_another(replicas, keys, synth_crops):
    database = replicas[0].database
    surfaces = ENROLLED[:3]
    with ThreadPoolExecutor(3) as pool:
        job_ids = list(pool.map(lambda i: bulk_job(replicas[i], keys.enroll, synth_crops, surfaces[i]), range(3)))

    def running_with_progress():
        for job_id, (status, owner, _) in jobs(database, job_ids).items():
            done = query_rows(database, "SELECT count(*) FROM enrollment_items WHERE job_id = :j AND status = 'done'",
                              j=job_id)[0][0]
            if status == "running" and owner and 1 <= done < PHOTOS_PER_JOB:
                return job_id, owner
        return None

    victim_job, owner = wait_until(running_with_progress, 120, "no job got under way")
    pid = int(owner.split(":")[1])
    victim = next(s for s in replicas if s.process.pid == pid)
    victim.kill()
    survivors = [s for s in replicas if s is not victim]

    ended = wait_until(lambda: (lambda j: j if all(v[0] not in ("queued", "running") for v in j.values()) else None)(
        jobs(database, job_ids)), 150, "the jobs did not all end")
    assert {status for status, _, _ in ended.values()} == {"done"}, ended
    assert all(owner is None for _, owner, _ in ended.values())  # every lease given back
    assert ended[victim_job][2].get("taken_over") == 1  # finished by another process
    assert all(not params.get("taken_over") for j, (_, _, params) in ended.items() if j != victim_job)
    items = query_rows(database, "SELECT job_id, status, image_id, error FROM enrollment_items WHERE job_id IN "
                                 f"({','.join(map(str, job_ids))})")
    assert len(items) == 3 * PHOTOS_PER_JOB and all(status == "done" for _, status, _, _ in items)
    image_ids = [image_id for _, _, image_id, _ in items]
    assert len(set(image_ids)) == len(image_ids)  # every photo enrolled once: no second image,
    assert not [error for *_, error in items if error]  # and no item found its photo already enrolled
    counts = dict(query_rows(database, "SELECT s.label, count(*) FROM images i JOIN surfaces s "
                                       "ON s.id = i.surface_id GROUP BY s.label"))
    assert {s: counts.get(s) for s in surfaces} == dict.fromkeys(surfaces, PHOTOS_PER_JOB)
    for server in survivors:
        with server.client(keys.enroll) as client:
            ready = client.get("/readyz").json()
        assert ready["status"]["index_generation"] == ready["status"]["database_generation"], ready


def test_writes_acknowledged_on_every_process_are_stored_and_ids_only_grow(replicas, keys):
    alive = [s for s in replicas if s.process.poll() is None]

    def create(i: int) -> tuple[int, int]:
        with alive[i % len(alive)].client(keys.enroll) as client:
            answer = client.post("/v1/trees", json={"external_ref": f"replica-tree-{i}"})
        assert answer.status_code == 201, answer.text
        return i, answer.json()["id"]

    with ThreadPoolExecutor(4) as pool:
        created = dict(pool.map(create, range(12)))
    stored = dict(query_rows(alive[0].database, "SELECT external_ref, id FROM trees WHERE external_ref LIKE 'replica-tree-%'"))
    assert stored == {f"replica-tree-{i}": tree_id for i, tree_id in created.items()}
    newest = max(created.values())
    with alive[0].client(keys.admin) as client:
        assert client.delete(f"/v1/trees/{newest}").status_code == 200
    with alive[-1].client(keys.enroll) as client:
        after = client.post("/v1/trees", json={"external_ref": "replica-tree-after"}).json()["id"]
    assert after > newest
