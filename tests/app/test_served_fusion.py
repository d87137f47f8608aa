"""A fusion served by a real `barkid serve --descriptor sift+deepbark`: readiness names it and its
learned model, enrolled photos identify their tree by the summed score, and `barkid calibrate`
with the same setting calibrates the fused score."""

from __future__ import annotations

import pytest

from indexer.pipeline.calibrate import cli as calibrate_cli
from indexer.serving.backends import load_selection
from indexer.serving.companion import COMPANION_PLAN
from tests.app.conftest import ENROLLED, NEVER_ENROLLED, Server, database_env, split
from tests.app.test_tree_decision import enroll_each, identify

FUSION = "sift+deepbark"


@pytest.fixture(scope="module")
def server(prepared, service_database_url):
    server = Server(prepared.data_dir, extra_env=database_env(service_database_url),
                    extra_args=("--descriptor", FUSION)).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def trees(server, keys, synth_crops) -> dict[str, int]:
    return enroll_each(server, keys.enroll, synth_crops)


def test_readiness_names_the_fusion_and_its_learned_model(server, trees):
    answer = server.client().get("/readyz")
    assert answer.status_code == 200, answer.text
    status = answer.json()["status"]
    assert status["descriptor"] == FUSION
    assert status["descriptor_model"].startswith("sift:")
    assert status["companion_model"].startswith("deepbark-int8:")
    assert status["images_without_companion"] == 0 and status["images"] > 0
    assert status["selection"] == f"{FUSION} named by the descriptor setting"
    plan = COMPANION_PLAN
    assert status["companion"] == {"keypoints": plan.keypoints, "shortlist": plan.shortlist, "thread": plan.thread}


def test_readiness_states_the_served_fusion_s_cost_against_its_budget(server, trees):
    cost = server.client().get("/readyz").json()["status"]["fusion_cost"]
    shipped = load_selection()["cost"]
    assert cost["ratio"] == shipped["ratio"] and cost["budget_ratio"] == shipped["budget_ratio"] == 1.15
    assert cost["within_budget"] is (shipped["ratio"] <= 1.15)
    assert cost["result"].startswith("$BARKID_DATA_ROOT/")


def test_held_out_photos_name_their_tree_by_the_fused_score(server, keys, trees, synth_crops):
    with server.client(keys.identify) as client:
        for label, tree_id in trees.items():
            body = identify(client, split(synth_crops, label)[1][0]).json()
            assert body["candidates"][0]["tree_id"] == tree_id, body
            assert body["descriptor_model"].startswith("sift:") and "+deepbark-int8:" in body["descriptor_model"]


def test_calibrate_with_the_fusion_calibrates_the_served_score(server, keys, trees, synth_crops, prepared,
                                                              service_database_url):
    positives = [str(p) for label in ENROLLED for p in split(synth_crops, label)[1]]
    negatives = [str(synth_crops / s) for s in NEVER_ENROLLED]
    database = ["--database-url", service_database_url] if service_database_url else []
    assert calibrate_cli(["--positives", *positives, "--negatives", *negatives, "--descriptor", FUSION,
                          "--data-dir", str(prepared.data_dir), *database, "--no-progress"]) == 0
    with server.client(keys.identify) as client:
        body = identify(client, split(synth_crops, ENROLLED[0])[1][0]).json()
    assert body["threshold_source"] == "calibrated", body
    assert body["novel"] is False
