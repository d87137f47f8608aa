"""A tree's sightings over HTTP: the kept identifications in which it reached the threshold,
newest first in cursor pages, whether each named it; a key sees those it asked for, an admin all."""

from __future__ import annotations

import pytest

from tests.app.conftest import assert_problem, split

LABEL = "EL-tree-1_frame-1"


@pytest.fixture(scope="module")
def sighted(server, keys, synth_crops) -> tuple[int, list[dict]]:
    """EL-tree-1 enrolled from four photos, and two held-out photos identified with the identify key."""
    enrolled, held_out = split(synth_crops, LABEL)
    with server.client(keys.enroll) as client:
        tree = client.post("/v1/trees", json={"external_ref": "EL-tree-1"}).json()
        files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in enrolled[:4]]
        assert client.post(f"/v1/trees/{tree['id']}/surfaces", files=files, data={"label": LABEL}).status_code == 201
    answers = []
    with server.client(keys.identify) as client:
        for photo in held_out[:2]:
            answer = client.post("/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")})
            assert answer.status_code == 200, answer.text
            answers.append(answer.json())
    return tree["id"], answers


def test_a_trees_sightings_are_its_identifications_newest_first(server, keys, sighted):
    tree_id, answers = sighted
    with server.client(keys.identify) as client:
        page = client.get(f"/v1/trees/{tree_id}/identifications")
    assert page.status_code == 200, page.text
    body = page.json()
    named = [a for a in answers if not a["novel"] and not a["ambiguous"] and a["candidates"][0]["tree_id"] == tree_id]
    assert named, "the held-out photos of the tree should be identified as it"
    ids = [s["identification_id"] for s in body["sightings"]]
    assert ids == sorted(ids, reverse=True) and set(ids) >= {a["identification_id"] for a in named}
    by_id = {s["identification_id"]: s for s in body["sightings"]}
    for answer in named:
        sighting = by_id[answer["identification_id"]]
        assert sighting["answer"] is True and sighting["ambiguous"] is False and sighting["photo_kept"] is True
        assert sighting["score"] == answer["candidates"][0]["score"]
        assert sighting["image_id"] == answer["candidates"][0]["image_id"]
    assert body["tree_id"] == tree_id and body["next_cursor"] is None


def test_sightings_are_paged_by_cursor_with_a_link_header(server, keys, sighted):
    tree_id, answers = sighted
    with server.client(keys.identify) as client:
        first = client.get(f"/v1/trees/{tree_id}/identifications", params={"limit": 1})
        second = client.get(f"/v1/trees/{tree_id}/identifications",
                            params={"limit": 1, "cursor": first.json()["next_cursor"]})
        other_tree = client.get("/v1/trees/999999/identifications")
        foreign = client.get(f"/v1/trees/{tree_id}/identifications", params={"cursor": "bm90LW91cnM"})
    assert first.status_code == 200 and len(first.json()["sightings"]) == 1
    assert 'rel="next"' in first.headers["Link"]
    assert second.status_code == 200 and len(second.json()["sightings"]) == 1
    assert second.json()["sightings"][0]["identification_id"] < first.json()["sightings"][0]["identification_id"]
    assert_problem(other_tree, 404, type="not-found")
    assert_problem(foreign, 422, type="invalid-cursor")


def test_a_key_sees_only_the_sightings_it_asked_for_and_an_admin_sees_all(server, keys, sighted):
    tree_id, _ = sighted
    with server.client(keys.identify) as client:
        own = client.get(f"/v1/trees/{tree_id}/identifications").json()["sightings"]
    with server.client(keys.enroll) as client:
        other = client.get(f"/v1/trees/{tree_id}/identifications")
    with server.client(keys.admin) as client:
        everyone = client.get(f"/v1/trees/{tree_id}/identifications").json()["sightings"]
    assert other.status_code == 200 and other.json()["sightings"] == []
    assert len(own) >= 2 and {s["identification_id"] for s in everyone} >= {s["identification_id"] for s in own}
