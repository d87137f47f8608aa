"""Sync against the real service: tree edits guarded by ETag / If-Match, cursor pages with a
Link header, tree filters (species, near, updated_since), a surface's photos paged and a photo's
stored bytes, one label per tree's surface, and duplicate photos across surfaces; on SQLite and
PostgreSQL (`-k postgres`)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta

import httpx
import pytest

from tests.app.conftest import DATABASE_ENGINES, Server, assert_problem, database_env, photos_of

MERGE_PATCH = "application/merge-patch+json"

pytestmark = pytest.mark.parametrize("database_engine", DATABASE_ENGINES, indirect=True, scope="module")


def new_tree(client: httpx.Client, ref: str, **fields) -> dict:
    answer = client.post("/v1/trees", json={"external_ref": ref, **fields})
    assert answer.status_code == 201, answer.text
    return answer.json() | {"etag": answer.headers["ETag"]}


def patch(client: httpx.Client, tree_id: int, body: dict, if_match: str | None) -> httpx.Response:
    headers = {"Content-Type": MERGE_PATCH} | ({"If-Match": if_match} if if_match is not None else {})
    return client.patch(f"/v1/trees/{tree_id}", content=httpx.Request("PATCH", "/", json=body).content,
                        headers=headers)


def test_a_tree_edit_needs_the_current_etag(server, keys):
    with server.client(keys.enroll) as client:
        tree = new_tree(client, "sync-edit", species="Ulmus americana", metadata={"planted": 1998, "tag": "a"})
        read = client.get(f"/v1/trees/{tree['id']}")
        assert read.headers["ETag"] == tree["etag"]
        edited = patch(client, tree["id"], {"species": "Ulmus rubra", "latitude": 46.8, "longitude": -71.2,
                                            "metadata": {"planted": None, "girth_cm": 212}}, tree["etag"])
        stale = patch(client, tree["id"], {"species": "Quercus alba"}, tree["etag"])
        missing = patch(client, tree["id"], {"species": "Quercus alba"}, None)
        half = patch(client, tree["id"], {"latitude": 10.0}, edited.headers.get("ETag"))
        after = client.get(f"/v1/trees/{tree['id']}").json()
    assert edited.status_code == 200, edited.text
    body = edited.json()
    assert body["species"] == "Ulmus rubra" and (body["latitude"], body["longitude"]) == (46.8, -71.2)
    assert body["metadata"] == {"tag": "a", "girth_cm": 212}
    assert body["version"] == tree["version"] + 1 and body["updated_at"] > tree["updated_at"]
    assert edited.headers["ETag"] != tree["etag"]
    assert_problem(stale, 412, type="precondition-failed")
    assert_problem(missing, 428, "If-Match", type="precondition-required")
    assert_problem(half, 422, "together", type="validation-error")
    assert after["species"] == "Ulmus rubra" and after["version"] == body["version"]


def test_a_deleted_trees_id_and_etag_never_name_the_tree_created_after_it(server, keys):
    with server.client(keys.admin) as client:
        gone = new_tree(client, "sync-deleted")
        assert client.delete(f"/v1/trees/{gone['id']}").status_code == 200
        after = new_tree(client, "sync-after-delete")
        old_etag = patch(client, after["id"], {"species": "Quercus alba"}, gone["etag"])
        same_id_etag = patch(client, after["id"], {"species": "Quercus alba"}, f'"tree-{after["id"]}-v1"')
        current = patch(client, after["id"], {"species": "Quercus alba"}, after["etag"])
    assert after["id"] > gone["id"]
    assert_problem(old_etag, 412, type="precondition-failed")
    assert_problem(same_id_etag, 412, type="precondition-failed")
    assert current.status_code == 200, current.text


def test_an_edit_with_if_match_star_or_to_a_taken_external_ref(server, keys):
    with server.client(keys.enroll) as client:
        new_tree(client, "sync-taken")
        tree = new_tree(client, "sync-star")
        clear = patch(client, tree["id"], {"species": None}, "*")
        taken = patch(client, tree["id"], {"external_ref": "sync-taken"}, "*")
        unknown = patch(client, 2**62, {"species": None}, "*")
    assert clear.status_code == 200 and clear.json()["species"] is None
    assert clear.json()["version"] == tree["version"]  # nothing changed: same version
    assert_problem(taken, 409, type="already-exists")
    assert_problem(unknown, 404, type="not-found")


def test_trees_are_paged_by_cursor_with_a_link_header(server, keys):
    with server.client(keys.enroll) as client:
        made = [new_tree(client, f"sync-page-{i}", species="Pinus pageana")["id"] for i in range(5)]
        seen, cursor, pages = [], None, 0
        while True:
            params = {"species": "Pinus pageana", "limit": 2} | ({"cursor": cursor} if cursor else {})
            answer = client.get("/v1/trees", params=params)
            assert answer.status_code == 200, answer.text
            page = answer.json()
            assert page["total"] == 5
            seen += [t["id"] for t in page["trees"]]
            pages += 1
            cursor = page["next_cursor"]
            if cursor is None:
                assert "Link" not in answer.headers
                break
            link = answer.headers["Link"]
            assert link.endswith('>; rel="next"') and f"cursor={cursor}" in link
            followed = client.get(link[1:link.index(">")])
            assert followed.json()["trees"][0]["id"] not in seen
        offset = client.get("/v1/trees", params={"species": "Pinus pageana", "offset": 3, "limit": 10}).json()
        foreign = client.get("/v1/trees", params={"species": "Other", "cursor": client.get(
            "/v1/trees", params={"species": "Pinus pageana", "limit": 1}).json()["next_cursor"]})
        garbage = client.get("/v1/trees", params={"cursor": "bm90LWEtY3Vyc29y"})
    assert seen == made and pages == 3
    assert [t["id"] for t in offset["trees"]] == made[3:]
    assert_problem(foreign, 422, type="invalid-cursor")
    assert_problem(garbage, 422, type="invalid-cursor")


def test_trees_are_filtered_by_distance_and_by_the_time_of_their_last_edit(server, keys):
    with server.client(keys.enroll) as client:
        here = new_tree(client, "sync-near-0", species="Betula near", latitude=46.8, longitude=-71.2)
        close = new_tree(client, "sync-near-1", species="Betula near", latitude=46.81, longitude=-71.2)  # 1.1 km
        far = new_tree(client, "sync-near-2", species="Betula near", latitude=46.9, longitude=-71.2)  # 11 km
        new_tree(client, "sync-near-3", species="Betula near")  # no location
        near = client.get("/v1/trees", params={"species": "Betula near", "near": "46.8,-71.2,5"}).json()
        time.sleep(1.1)
        since = datetime.now(UTC)
        edited = patch(client, far["id"], {"metadata": {"visited": True}}, far["etag"])
        changed = client.get("/v1/trees", params={"species": "Betula near", "updated_since": since.isoformat()})
        naive = client.get("/v1/trees", params={"species": "Betula near",
                                                "updated_since": (since - timedelta(hours=1)).replace(
                                                    tzinfo=None).isoformat()}).json()
        bad_near = client.get("/v1/trees", params={"near": "91,0,5"})
    assert [t["id"] for t in near["trees"]] == [here["id"], close["id"]] and near["total"] == 2
    assert edited.status_code == 200
    assert [t["id"] for t in changed.json()["trees"]] == [far["id"]]
    assert naive["total"] == 4
    assert_problem(bad_near, 422, type="validation-error")


def test_a_surfaces_photos_are_paged_and_each_photo_is_served_as_stored(server, keys, synth_crops):
    photos = photos_of(synth_crops, "RP-tree-1_frame-1")[:3]
    with server.client(keys.enroll) as client:
        tree = new_tree(client, "sync-photos")
        created = client.post(f"/v1/trees/{tree['id']}/surfaces",
                              files=[("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos])
        assert created.status_code == 201, created.text
        surface_id = created.json()["id"]
        first = client.get(f"/v1/surfaces/{surface_id}/images", params={"limit": 2})
        second = client.get(first.headers["Link"][1:first.headers["Link"].index(">")])
    with server.client(keys.identify) as client:  # lookup or above
        photo = client.get(f"/v1/images/{created.json()['images'][0]['id']}/photo")
        missing = client.get("/v1/images/999999999/photo")
    ids = [i["id"] for i in created.json()["images"]]
    assert [i["id"] for i in first.json()["images"]] == ids[:2] and first.json()["next_cursor"]
    assert [i["id"] for i in second.json()["images"]] == ids[2:] and second.json()["next_cursor"] is None
    assert photo.status_code == 200 and photo.headers["content-type"] == "image/jpeg"
    assert photo.content == photos[0].read_bytes()
    assert_problem(missing, 404, type="not-found")


def test_a_photo_enrolled_on_another_surface_is_409_unless_allowed(server, keys, synth_crops):
    photo = photos_of(synth_crops, "EL-tree-2_frame-1")[-1]
    upload = [("photos", (photo.name, photo.read_bytes(), "image/jpeg"))]
    with server.client(keys.enroll) as client:
        one, two = new_tree(client, "sync-dup-1"), new_tree(client, "sync-dup-2")
        first = client.post(f"/v1/trees/{one['id']}/surfaces", files=upload)
        refused = client.post(f"/v1/trees/{two['id']}/surfaces", files=upload)
        allowed_form = client.post(f"/v1/trees/{two['id']}/surfaces", files=upload, data={"allow_duplicate": "true"})
        other = client.post(f"/v1/trees/{two['id']}/surfaces", files=upload)
        allowed_query = client.post(f"/v1/surfaces/{first.json()['id']}/images?allow_duplicate=true", files=upload)
        two_after = client.get(f"/v1/trees/{two['id']}").json()
    assert first.status_code == 201, first.text
    image = first.json()["images"][0]
    problem = assert_problem(refused, 409, type="duplicate-image")
    assert (problem["existing_image_id"], problem["surface_id"]) == (image["id"], first.json()["id"])
    assert allowed_form.status_code == 201, allowed_form.text
    assert_problem(other, 409, type="duplicate-image")
    assert_problem(allowed_query, 409, type="duplicate-image")  # on its own surface: always refused
    assert two_after["surface_count"] == 1


def test_two_surfaces_created_at_once_on_one_tree_get_different_frame_labels(server, keys, synth_crops):
    photos = photos_of(synth_crops, "EL-tree-1_frame-1")
    with server.client(keys.enroll) as client:
        tree = new_tree(client, "sync-labels")
    answers: list[httpx.Response] = []

    def create(photo) -> None:
        with server.client(keys.enroll) as client:
            answers.append(client.post(f"/v1/trees/{tree['id']}/surfaces",
                                       files=[("photos", (photo.name, photo.read_bytes(), "image/jpeg"))],
                                       data={"allow_duplicate": "true"}))

    threads = [threading.Thread(target=create, args=(photo,)) for photo in photos[2:5]]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    assert [a.status_code for a in answers] == [201, 201, 201], [a.text for a in answers]
    assert sorted(a.json()["label"] for a in answers) == [f"sync-labels_frame-{n}" for n in (1, 2, 3)]
    with server.client(keys.enroll) as client:
        again = client.post(f"/v1/trees/{tree['id']}/surfaces", data={"label": "sync-labels_frame-2"},
                            files=[("photos", (photos[6].name, photos[6].read_bytes(), "image/jpeg"))])
    assert_problem(again, 409, type="already-exists")


def test_two_processes_on_one_postgresql_database_give_one_tree_different_labels_and_share_keys(
        server, keys, synth_crops, prepared, service_database_url, database_engine):
    """Across processes only the database orders writers: the tree row lock and the unique label
    (a losing transaction takes the next frame), and the idempotency table."""
    if database_engine != "postgres":
        pytest.skip("two service processes share a database on PostgreSQL")
    other = Server(prepared.data_dir, extra_env=database_env(service_database_url)).start(timeout=120)
    try:
        photos = photos_of(synth_crops, "RP-tree-1_frame-1")
        with server.client(keys.enroll) as client:
            tree = new_tree(client, "sync-two-processes")

        def create(pair) -> httpx.Response:
            target, photo = pair
            with target.client(keys.enroll) as client:
                return client.post(f"/v1/trees/{tree['id']}/surfaces", params={"allow_duplicate": "true"},
                                   files=[("photos", (photo.name, photo.read_bytes(), "image/jpeg"))])

        with ThreadPoolExecutor(2) as pool:
            answers = list(pool.map(create, [(server, photos[0]), (other, photos[1])]))
        key = {"Idempotency-Key": "sync-two-processes-key"}
        with server.client(keys.enroll) as first, other.client(keys.enroll) as second:
            made = first.post("/v1/trees", json={"external_ref": "sync-two-processes-2"}, headers=key)
            replayed = second.post("/v1/trees", json={"external_ref": "sync-two-processes-2"}, headers=key)
    finally:
        other.stop()
    assert [a.status_code for a in answers] == [201, 201], [a.text for a in answers]
    assert sorted(a.json()["label"] for a in answers) == ["sync-two-processes_frame-1", "sync-two-processes_frame-2"]
    assert made.status_code == replayed.status_code == 201
    assert replayed.headers["Idempotent-Replayed"] == "true" and replayed.json() == made.json()
