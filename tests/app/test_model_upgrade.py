"""A model upgrade on a live service (real `barkid serve`, real SQLite, FAISS and ONNX model): the
new model's signatures computed beside the served ones and calibrated while identify keeps
answering with the old model, one switch, rollback, and a job resumed after the process is killed."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from tests.app.conftest import ENROLLED, NEVER_ENROLLED, VOCABULARY_K, Server, assert_problem, photos_of, split
from tests.support.model_upgrade import calibration_folders, enroll_forest, store_vocabulary

ENROLLED_PHOTOS = 6  # per surface: a tiny forest keeps the upgrade's recompute short
NEW_MODEL = "rootsift"  # every photo read again: its own vocabulary, another descriptor


@pytest.fixture(scope="module")
def calibration_sets(prepared, synth_crops: Path) -> dict[str, list[str]]:
    """Folders inside the data directory: held-out photos of the enrolled surfaces (positives) and
    photos of never-enrolled surfaces (negatives)."""
    return calibration_folders(prepared.data_dir, [p for s in ENROLLED for p in split(synth_crops, s)[1]],
                               [p for s in NEVER_ENROLLED for p in photos_of(synth_crops, s)[:4]])


@pytest.fixture(scope="module")
def server(prepared, synth_crops):
    """A served forest of three surfaces, and a vocabulary of the new model stored beside the
    served model's (what `barkid index vocab --descriptor rootsift` leaves)."""
    store_vocabulary(None, prepared.data_dir, NEW_MODEL, [synth_crops / s for s in NEVER_ENROLLED], VOCABULARY_K)
    server = Server(prepared.data_dir).start()
    enroll_forest(server, prepared.keys.enroll, {label: split(synth_crops, label)[0][:ENROLLED_PHOTOS]
                                                  for label in ENROLLED})
    yield server
    server.stop()


class IdentifyLoad:
    """One client identifying held-out photos back to back: (status, model, threshold, source, best tree)."""

    def __init__(self, server: Server, key: str, photos: list[Path]) -> None:
        self.server, self.key, self.photos = server, key, photos
        self.answers: list[tuple[int, str | None, float | None, str | None, str | None]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> IdentifyLoad:
        self._thread.start()
        return self

    def __exit__(self, *_) -> None:
        self._stop.set()
        self._thread.join(120)

    def _run(self) -> None:
        with self.server.client(self.key) as client:
            while not self._stop.is_set():
                photo = self.photos[len(self.answers) % len(self.photos)]
                answer = client.post("/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")})
                body = answer.json() if answer.status_code == 200 else {}
                best = (body.get("candidates") or [{}])[0].get("external_ref")
                self.answers.append((answer.status_code, body.get("descriptor_model"), body.get("threshold"),
                                     body.get("threshold_source"), best))

    def wait_for(self, model: str, count: int = 3, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while sum(1 for a in self.answers if a[1] == model) < count:
            assert time.monotonic() < deadline, f"no {count} answers of {model}: {self.answers[-5:]}"
            time.sleep(0.1)


def readiness(server: Server) -> dict:
    answer = server.client().get("/readyz")
    assert answer.status_code == 200, answer.text
    return answer.json()["status"]


def wait_for_status(server: Server, key: str, wanted: str, timeout: float = 120) -> dict:
    """Poll GET /v1/admin/reindex until the upgrade's status is `wanted` (failed ends the wait)."""
    deadline = time.monotonic() + timeout
    with server.client(key) as client:
        while True:
            record = client.get("/v1/admin/reindex").json()
            if record["status"] in (wanted, "failed"):
                assert record["status"] == wanted, record
                return record
            assert time.monotonic() < deadline, record
            time.sleep(0.1)


def test_bad_upgrade_requests_get_problems_and_change_nothing(server, keys, calibration_sets, tmp_path):
    with server.client(keys.admin) as client:
        assert_problem(client.get("/v1/admin/reindex"), 404, "no model upgrade")
        assert_problem(client.post("/v1/admin/reindex/rollback"), 409, "no model switch", type="model-upgrade-conflict")
        (server.data_dir / "empty").mkdir()
        for body, status, words in (
                ({**calibration_sets, "descriptor": "nonsense"}, 422, ()),
                ({**calibration_sets, "descriptor": NEW_MODEL, "target_far": 2}, 422, ()),
                ({**calibration_sets, "descriptor": NEW_MODEL, "negatives": ["empty"]}, 400, ("0 negatives",)),
                ({**calibration_sets, "descriptor": NEW_MODEL, "positives": ["absent"]}, 400, ("no such file",)),
                ({**calibration_sets, "descriptor": NEW_MODEL, "positives": ["x" * 300]}, 400, ()),
                ({**calibration_sets, "descriptor": NEW_MODEL, "positives": [str(server.data_dir / "calibration")]},
                 400, ("inside the data directory",)),
                ({**calibration_sets, "descriptor": NEW_MODEL, "negatives": ["../calibration"]}, 400, ("'..'",)),
                ({**calibration_sets, "descriptor": NEW_MODEL, "negatives": ["."]}, 400, ()),
                ({**calibration_sets, "descriptor": NEW_MODEL, "weights_dir": str(tmp_path / "absent")}, 400,
                 ("not a folder",)),
                ({**calibration_sets, "descriptor": "auto"}, 409, ("served now",))):
            assert_problem(client.post("/v1/admin/reindex", json=body), status, *words)
        assert_problem(client.get("/v1/admin/reindex"), 404)
    with server.client(keys.enroll) as client:
        assert_problem(client.post("/v1/admin/reindex", json={**calibration_sets, "descriptor": NEW_MODEL}), 403)
    assert readiness(server)["model_upgrade"] is None


def test_an_upgrade_under_identify_load_fails_no_request_and_mixes_no_models(server, keys, calibration_sets,
                                                                             synth_crops):
    before = readiness(server)
    old_model = before["descriptor_model"] + (f"+{before['companion_model']}" if before["companion_model"] else "")
    held_out = [p for s in ENROLLED for p in split(synth_crops, s)[1]]
    progress_seen = []
    with IdentifyLoad(server, keys.identify, held_out) as load, server.client(keys.admin) as admin:
        load.wait_for(old_model, 1)
        started = admin.post("/v1/admin/reindex", json={**calibration_sets, "descriptor": NEW_MODEL})
        assert started.status_code == 202, started.text
        assert started.json()["status"] == "reindexing"
        assert_problem(admin.post("/v1/admin/reindex", json={**calibration_sets, "descriptor": "sift"}), 409,
                       "running", type="model-upgrade-conflict")
        with server.client(keys.enroll) as enroll:  # enrolled while the job runs: caught up before the switch
            tree = enroll.post("/v1/trees", json={"external_ref": "EL-tree-9"})
            photo = split(synth_crops, ENROLLED[0])[0][ENROLLED_PHOTOS]
            added = enroll.post(f"/v1/trees/{tree.json()['id']}/surfaces", data={"label": "EL-tree-9_frame-1"},
                                files=[("photos", (photo.name, photo.read_bytes(), "image/jpeg"))])
            assert added.status_code == 201, added.text
        deadline = time.monotonic() + 120
        while (state := readiness(server)["model_upgrade"])["status"] in ("reindexing", "calibrating"):
            progress_seen.append((state["status"], state["done"], state["photos"]))
            assert time.monotonic() < deadline, state
            time.sleep(0.2)
        record = wait_for_status(server, keys.admin, "switched")
        new_model = record["target_model"]
        load.wait_for(new_model)
        after = readiness(server)
        rolled = admin.post("/v1/admin/reindex/rollback")
        assert rolled.status_code == 200, rolled.text
        assert rolled.json()["status"] == "rolled_back"
        load.wait_for(old_model, sum(1 for a in load.answers if a[1] == old_model) + 3)
    print(f"identify answers: {len(load.answers)} ({sum(1 for a in load.answers if a[1] == old_model)} "
          f"{old_model}, {sum(1 for a in load.answers if a[1] != old_model)} {new_model}); progress seen "
          f"{progress_seen[:1]} … {progress_seen[-1:]}")
    assert progress_seen and progress_seen[0][0] == "reindexing"
    assert all(a[0] == 200 for a in load.answers), [a for a in load.answers if a[0] != 200]
    models = [a[1] for a in load.answers]
    assert set(models) == {old_model, new_model}
    changes = [m for i, m in enumerate(models) if i == 0 or m != models[i - 1]]
    assert changes == [old_model, new_model, old_model]  # one switch, one rollback, no answer in between
    for model in (old_model, new_model):  # each answer decided with its own model's threshold
        assert len({(a[2], a[3]) for a in load.answers if a[1] == model}) == 1
    assert {(a[2], a[3]) for a in load.answers if a[1] == new_model} == {(record["calibration"]["threshold"],
                                                                         "calibrated")}
    assert after["descriptor"] == NEW_MODEL and after["model_upgrade"]["status"] == "switched"
    assert after["indexed_images"] == after["images"] == len(ENROLLED) * ENROLLED_PHOTOS + 1
    assert after["stale_images"] == 0
    assert record["counts"]["recomputed"] >= len(ENROLLED) * ENROLLED_PHOTOS
    assert readiness(server)["descriptor_model"] == before["descriptor_model"]


def test_an_upgrade_killed_midway_is_resumed_by_the_next_start(server, keys, calibration_sets):
    # SIFT's signatures kept, the companion dropped or added: whichever `auto` does not serve now
    target = "sift" if readiness(server)["companion_model"] else "sift+deepbark"
    with server.client(keys.admin) as admin:
        started = admin.post("/v1/admin/reindex", json={**calibration_sets, "descriptor": target})
        assert started.status_code == 202, started.text
    wait_for_status(server, keys.admin, "calibrating")
    server.kill()
    server.start()
    record = wait_for_status(server, keys.admin, "switched")
    assert record["calibration"]["positives"] == len(ENROLLED) * 2
    status = readiness(server)
    assert status["descriptor"] == target and (status["companion_model"] is None) == (target == "sift")
    assert status["threshold_source"] == "calibrated" and status["threshold"] == record["calibration"]["threshold"]
