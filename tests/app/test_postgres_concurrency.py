"""Two `barkid serve` processes (two real uvicorns on two ports) on one PostgreSQL database and one
data dir, written to at the same time: every 2xx is stored exactly once, a write raced on both
processes succeeds on one and is refused (409) on the other, no index generation is lost, and
each process's FAISS index holds exactly the database's images once it has caught up."""

from __future__ import annotations

import itertools
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from tests.app.conftest import ENROLLED, Server, database_env, photos_of, query_rows, split

pytestmark = pytest.mark.parametrize("database_engine", ["postgres"], indirect=True, scope="module")

SURFACES = (ENROLLED[0], ENROLLED[2])  # EL-tree-1_frame-1, RP-tree-1_frame-1
PHOTOS_PER_SURFACE = 6
REQUESTS_PER_SERVER = 2  # at most the signature slots of a 2-core machine: nothing is answered 503


@pytest.fixture(scope="module")
def servers(prepared, service_database_url):
    """Two servers on the module's PostgreSQL database and data dir, started at the same time
    (both migrate and recover on start)."""
    pair = [Server(prepared.data_dir, extra_env=database_env(service_database_url)) for _ in range(2)]
    with ThreadPoolExecutor(2) as pool:
        list(pool.map(lambda s: s.start(timeout=120), pair))
    yield pair
    for server in pair:
        server.stop()


def post_photo(server: Server, key: str, path: str, photo: Path, data: dict | None = None):
    with server.client(key) as client:
        return client.post(path, files=[("photos", (photo.name, photo.read_bytes(), "image/jpeg"))], data=data)


def on_both_at_once(servers, call):
    """`call(server)` on both servers at the same moment; the two answers."""
    with ThreadPoolExecutor(2) as pool:
        return list(pool.map(call, servers))


def interleaved(servers, calls):
    """Run `calls` [(server index, fn(server))] with REQUESTS_PER_SERVER at a time on each server;
    the answers in the order of `calls`."""
    pools = [ThreadPoolExecutor(REQUESTS_PER_SERVER) for _ in servers]
    try:
        futures = [pools[i].submit(fn, servers[i]) for i, fn in calls]
        return [f.result() for f in futures]
    finally:
        for pool in pools:
            pool.shutdown()


def generation(database: str) -> int:
    rows = query_rows(database, "SELECT value FROM settings WHERE key = 'index_generation'")
    return int(rows[0][0]) if rows else 0  # no row before the first write


@pytest.fixture(scope="module")
def enrolled(servers, keys, synth_crops):
    """SURFACES enrolled through both servers at once: each tree created on one server, each
    surface with its first photo, then the other photos one request each, alternating servers.
    Returns {"surfaces": {label: surface id}, "images": {image id: (photo, server index)},
    "generations": (before, after)}."""
    database = servers[0].database
    before = generation(database)
    surfaces, images = {}, {}
    for i, label in enumerate(SURFACES):
        with servers[i % 2].client(keys.enroll) as client:
            tree = client.post("/v1/trees", json={"external_ref": label.split("_")[0]})
            assert tree.status_code == 201, tree.text
        photos = split(synth_crops, label)[0][:PHOTOS_PER_SURFACE]
        created = post_photo(servers[i % 2], keys.enroll, f"/v1/trees/{tree.json()['id']}/surfaces", photos[0],
                             {"label": label})
        assert created.status_code == 201, created.text
        surfaces[label] = created.json()["id"]
        images[created.json()["images"][0]["id"]] = (photos[0], i % 2)
    calls, sent = [], []
    for n, (label, photo) in enumerate(itertools.chain.from_iterable(
            zip(*[[(label, p) for p in split(synth_crops, label)[0][1:PHOTOS_PER_SURFACE]] for label in SURFACES]))):
        path = f"/v1/surfaces/{surfaces[label]}/images"
        calls.append((n % 2, lambda server, path=path, photo=photo: post_photo(server, keys.enroll, path, photo)))
        sent.append((photo, n % 2))
    for answer, (photo, index) in zip(interleaved(servers, calls), sent):
        assert answer.status_code == 201, answer.text
        images[answer.json()["images"][0]["id"]] = (photo, index)
    return {"surfaces": surfaces, "images": images, "generations": (before, generation(database))}


def test_trees_created_on_both_processes_at_once_exist_once_each(servers, keys):
    refs = [f"CC-tree-{i}" for i in range(6)]

    def create(ref):
        def call(server):
            with server.client(keys.enroll) as client:
                return client.post("/v1/trees", json={"external_ref": ref})
        return call

    answers = interleaved(servers, [(i % 2, create(ref)) for i, ref in enumerate(refs)])
    assert [a.status_code for a in answers] == [201] * len(refs)
    raced = on_both_at_once(servers, create("CC-tree-raced"))
    assert sorted(a.status_code for a in raced) == [201, 409], [a.text for a in raced]
    rows = query_rows(servers[0].database, "SELECT id, external_ref FROM trees WHERE external_ref LIKE 'CC-%'")
    assert sorted(r[1] for r in rows) == sorted([*refs, "CC-tree-raced"])
    assert sorted(r[0] for r in rows) == sorted(a.json()["id"] for a in [*answers, *raced] if a.status_code == 201)


def test_every_enrollment_answered_201_is_stored_exactly_once(servers, enrolled):
    database = servers[0].database
    ids = ",".join(str(s) for s in enrolled["surfaces"].values())
    rows = query_rows(database, f"SELECT id, surface_id, sha256 FROM images WHERE surface_id IN ({ids})")
    assert sorted(r[0] for r in rows) == sorted(enrolled["images"])
    assert len({(r[1], r[2]) for r in rows}) == len(rows)  # no photo twice on a surface
    assert len(rows) == len(SURFACES) * PHOTOS_PER_SURFACE
    [(signatures,)] = query_rows(database, "SELECT count(*) FROM signatures s JOIN signature_bows b "
                                           f"ON b.signature_id = s.id WHERE s.image_id IN "
                                           f"({','.join(str(r[0]) for r in rows)})")
    assert signatures == len(rows)  # one searchable signature each (a fusion's companion rows carry no BoW)
    before, after = enrolled["generations"]
    assert after - before == len(rows)  # one generation per enrollment: none lost to a race


def test_the_same_photo_or_label_raced_on_both_processes_is_taken_once(servers, keys, enrolled, synth_crops):
    label = SURFACES[0]
    surface_id = enrolled["surfaces"][label]
    spare = split(synth_crops, label)[1][0]  # a held-out photo, not enrolled yet
    raced = on_both_at_once(servers, lambda s: post_photo(s, keys.enroll, f"/v1/surfaces/{surface_id}/images", spare))
    assert sorted(a.status_code for a in raced) == [201, 409], [a.text for a in raced]
    winner = next(a for a in raced if a.status_code == 201).json()["images"][0]["id"]
    [(tree_id,)] = query_rows(servers[0].database, "SELECT tree_id FROM surfaces WHERE id = :id", id=surface_id)
    photo = photos_of(synth_crops, label)[-1]
    new_label = on_both_at_once(servers, lambda s: post_photo(
        s, keys.enroll, f"/v1/trees/{tree_id}/surfaces", photo, {"label": f"{label}-raced"}))
    assert sorted(a.status_code for a in new_label) == [201, 409], [a.text for a in new_label]
    labels = [r[0] for r in query_rows(servers[0].database, "SELECT label FROM surfaces WHERE tree_id = :t", t=tree_id)]
    assert len(labels) == len(set(labels)) and f"{label}-raced" in labels
    with servers[0].client(keys.admin) as admin:  # leave the enrolled set as the fixture made it
        assert admin.delete(f"/v1/images/{winner}").status_code == 200
        created = next(a for a in new_label if a.status_code == 201).json()
        assert admin.delete(f"/v1/surfaces/{created['id']}").status_code == 200


def test_each_process_index_holds_exactly_the_database_images_after_it_catches_up(servers, keys, enrolled):
    """/readyz brings a process whose index is behind the database up to it (a rebuild, or the
    other process's saved file when that is current); then index size and generation agree."""
    for server in servers:
        with server.client() as client:
            ready = client.get("/readyz")
        assert ready.status_code == 200, ready.text
        status = ready.json()["status"]
        assert status["index_generation"] == status["database_generation"] == generation(server.database)
        assert status["indexed_images"] == status["images"] - status["stale_images"]


def test_a_photo_enrolled_on_one_process_is_identified_on_the_other(servers, keys, enrolled):
    """The exact enrolled photo, asked on the process that did not enroll it, finds its own row:
    identify refreshes a stale index before it searches."""
    by_server = {0: [], 1: []}
    for image_id, (photo, index) in enrolled["images"].items():
        by_server[index].append((image_id, photo))
    for index, pairs in by_server.items():
        other = servers[1 - index]
        for image_id, photo in pairs[:2]:
            with other.client(keys.identify) as client:
                answer = client.post("/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")})
            assert answer.status_code == 200, answer.text
            best = answer.json()["candidates"][0]
            assert best["image_id"] == image_id, (best, image_id)


def test_a_deletion_on_one_process_is_seen_by_the_other(servers, keys, enrolled):
    image_id, (photo, index) = next(iter(enrolled["images"].items()))
    deleter, other = servers[1 - index], servers[index]  # delete where it was not enrolled
    with deleter.client(keys.admin) as admin:
        assert admin.delete(f"/v1/images/{image_id}").status_code == 200
    with other.client(keys.identify) as client:
        answer = client.post("/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")})
        assert answer.status_code == 200, answer.text
        assert image_id not in [c["image_id"] for c in answer.json()["candidates"]]
        status = client.get("/readyz").json()["status"]
    assert status["index_generation"] == status["database_generation"]
    assert status["indexed_images"] == status["images"] - status["stale_images"]
