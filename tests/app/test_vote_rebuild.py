"""A real `barkid serve` whose vote index file is lost answers while the replacement is built.

The test process holds the file's build lock as another process of the data dir would while it
builds: the server serves the bag of words, `/readyz` is ready and says so, and once the lock is
given back the server builds the file, saves it and serves the votes.
"""

from __future__ import annotations

import time

import httpx

from indexer.serving.vote_rebuild import BuildLock, build_lock_path
from indexer.store.vote_index import VoteIndex
from tests.app.conftest import ENROLLED, Server, split

WAIT_S = 120.0  # a bound on waiting for the build, never a speed target


def _readiness(server: Server) -> dict:
    answer = httpx.get(server.url + "/readyz", timeout=30.0)
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["ready"] is True, body
    return body["status"]["votes"]


def _until_serving(server: Server, serving: str) -> dict:
    deadline = time.monotonic() + WAIT_S
    votes = _readiness(server)
    while votes["serving"] != serving and time.monotonic() < deadline:
        time.sleep(0.2)
        votes = _readiness(server)
    assert votes["serving"] == serving, votes
    return votes


def _identify(client: httpx.Client, photo) -> dict:
    answer = client.post("/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")})
    assert answer.status_code == 200, answer.text
    return answer.json()


def test_a_service_whose_vote_index_is_lost_answers_from_the_bag_of_words_until_the_file_is_built(
        prepared, keys, synth_crops):
    data_dir = prepared.data_dir
    server = Server(data_dir).start()
    try:
        with server.client(keys.enroll) as client:
            tree = client.post("/v1/trees", json={"external_ref": "EL-tree-1"}).json()["id"]
            photos, held_out = split(synth_crops, ENROLLED[0])
            files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
            assert client.post(f"/v1/trees/{tree}/surfaces", files=files).status_code == 201
        assert _until_serving(server, "votes")["rebuild"] == "background"  # what `barkid serve` does
    finally:
        server.stop()
    votes_file = data_dir / "barkid.votes.faiss"
    for lost in (votes_file, votes_file.with_name(votes_file.name + ".json")):
        lost.unlink()
    lock = BuildLock(build_lock_path(votes_file))
    assert lock.acquire()
    server = Server(data_dir).start()
    try:
        votes = _until_serving(server, "bow")
        assert votes["building"]["waiting"] is True and votes["building"]["reason"].startswith("no vote index")
        with server.client(keys.identify) as client:
            body = _identify(client, held_out[0])
            assert body["candidates"][0]["external_ref"] == "EL-tree-1" and not body["novel"]
            assert "bow_search" in body["stages_ms"] and "votes" not in body["stages_ms"]
            lock.release()
            votes = _until_serving(server, "votes")
            assert votes["building"] is None and votes["photos"] == len(photos)
            assert VoteIndex.load(votes_file).image_ids() and len(VoteIndex.load(votes_file).image_ids()) == len(photos)
            body = _identify(client, held_out[0])
            assert body["candidates"][0]["external_ref"] == "EL-tree-1" and "votes" in body["stages_ms"]
    finally:
        lock.release()
        server.stop()
