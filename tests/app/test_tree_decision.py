"""The tree-level decision and the served descriptor, against a real `barkid serve`: readiness
names the descriptor `auto` serves and why; `barkid calibrate` stores a tree margin that
identifications then use; a photo enrolled on two trees is answered ambiguous with both trees,
never `novel: false` with one."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from indexer.pipeline.calibrate import cli as calibrate_cli
from indexer.serving.backends import choose_descriptor, load_selection, split_descriptor
from indexer.store.database import SETTING_THRESHOLD_INFO, Store, default_database_url
from tests.app.conftest import ENROLLED, NEVER_ENROLLED, photos_of, split

TWIN_SURFACE = "EL-tree-1_frame-1"  # its photos are enrolled a second time, on another tree


def identify(client, photo: Path, **form):
    return client.post("/v1/identify", files={"photo": (photo.name, photo.read_bytes(), "image/jpeg")}, data=form)


def enroll(client, ref: str, label: str, photos: list[Path], **form: str) -> int:
    """Create tree `ref` with one surface of `photos` (`form`: more form fields); returns the tree id."""
    tree = client.post("/v1/trees", json={"external_ref": ref})
    assert tree.status_code == 201, tree.text
    files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
    surface = client.post(f"/v1/trees/{tree.json()['id']}/surfaces", files=files, data={"label": label, **form})
    assert surface.status_code == 201, surface.text
    return tree.json()["id"]


def enroll_each(server, key: str, synth_crops: Path) -> dict[str, int]:
    """Each ENROLLED surface on its own tree, with its enrollment photos (surface label -> tree id)."""
    with server.client(key) as client:
        return {label: enroll(client, label.split("_")[0], label, split(synth_crops, label)[0]) for label in ENROLLED}


@pytest.fixture(scope="module")
def trees(server, keys, synth_crops) -> dict[str, int]:
    """Each ENROLLED surface on its own tree (surface label -> tree id)."""
    return enroll_each(server, keys.enroll, synth_crops)


def test_readiness_names_the_served_descriptor_and_why(server):
    answer = server.client().get("/readyz")
    assert answer.status_code == 200, answer.text
    status = answer.json()["status"]
    choice = choose_descriptor("auto")
    assert status["descriptor"] == choice.descriptor
    assert status["descriptor_model"].startswith(split_descriptor(choice.descriptor)[0])  # a fusion's: SIFT's
    assert status["selection"] == choice.reason and status["selection"]
    assert status["min_margin"] > 0 and status["margin_source"] in {"default", "calibrated"}


def test_readiness_states_the_registry_figures_of_the_served_choice_against_the_time_budget(server):
    status = server.client().get("/readyz").json()["status"]
    registry = load_selection()["registry"]
    figures = status["registry"]
    row = registry["sizes"][str(figures["photos"])][status["descriptor"]]
    assert figures["descriptor"] == status["descriptor"] and figures["photos"] == registry["photos"]
    assert (figures["right"], figures["p50_ms"]) == (row["right"], row["p50_ms"])
    assert figures["within_budget"] is (row["p50_ms"] <= registry["time_budget_ms"] == figures["time_budget_ms"])
    assert figures["target_size_measured"] is (figures["photos"] >= registry["targets"]["photos"])
    assert figures["targets_met"] == registry["targets_met"][status["descriptor"]]
    assert figures["says"] in status["selection"] and f"among {figures['photos']} registry photos" in figures["says"]


def test_a_held_out_photo_of_one_tree_names_that_tree_and_is_not_ambiguous(server, keys, trees, synth_crops):
    with server.client(keys.identify) as client:
        for label, tree_id in trees.items():
            body = identify(client, split(synth_crops, label)[1][0]).json()
            assert body["novel"] is False and body["ambiguous"] is False, body
            assert body["candidates"][0]["tree_id"] == tree_id
            assert body["margin"] >= body["min_margin"]


def test_calibrate_stores_a_tree_margin_that_identify_then_uses(server, keys, trees, synth_crops, prepared):
    positives = [str(p) for label in ENROLLED for p in split(synth_crops, label)[1]]
    negatives = [str(synth_crops / s) for s in NEVER_ENROLLED]
    assert calibrate_cli(["--positives", *positives, "--negatives", *negatives,
                          "--data-dir", str(prepared.data_dir)]) == 0
    store = Store(default_database_url(prepared.data_dir), prepared.data_dir)
    try:
        record = store.get_json_setting(SETTING_THRESHOLD_INFO)
    finally:
        store.dispose()
    assert record["min_margin"] > 0
    assert 0.0 <= record["margin_false_decided_rate"] <= record["target_false_accept_rate"]
    assert record["margin_positives"] >= 1 and 0.0 <= record["margin_decided_rate"] <= 1.0
    with server.client(keys.identify) as client:
        body = identify(client, split(synth_crops, ENROLLED[1])[1][0]).json()
    assert body["threshold_source"] == "calibrated"
    assert body["min_margin"] == record["min_margin"]
    status = server.client().get("/readyz").json()["status"]
    assert (status["min_margin"], status["margin_source"]) == (record["min_margin"], "calibrated")


def test_the_same_photos_on_two_trees_are_ambiguous_with_both_trees(server, keys, trees, synth_crops):
    enrolled, held_out = split(synth_crops, TWIN_SURFACE)
    with server.client(keys.enroll) as client:
        # the same photos on a second tree: refused (409 duplicate-image) unless allowed
        twin = enroll(client, "TWIN-tree-1", "TWIN-tree-1_frame-1", enrolled, allow_duplicate="true")
    with server.client(keys.identify) as client:
        for photo, top_k in ((held_out[0], "1"), (enrolled[0], "3")):
            answer = identify(client, photo, top_k=top_k)
            assert answer.status_code == 200, answer.text
            body = answer.json()
            assert body["novel"] is False and body["ambiguous"] is True, json.dumps(body)[:400]
            assert body["margin"] < body["min_margin"]
            assert {c["tree_id"] for c in body["candidates"][:2]} == {trees[TWIN_SURFACE], twin}
            # the same GV scores; their vote checks may differ by the pair a tie at the LNBNN
            # background gives one twin and not the other (a tree scores its best two photos' mean)
            assert abs(body["candidates"][0]["score"] - body["candidates"][1]["score"]) <= 1.0
        # a photo of a tree enrolled once still names it
        other = ENROLLED[2]
        body = identify(client, split(synth_crops, other)[1][0]).json()
        assert body["ambiguous"] is False and body["candidates"][0]["tree_id"] == trees[other]


def test_a_novel_photo_is_novel_and_not_ambiguous(server, keys, trees, synth_crops):
    with server.client(keys.identify) as client:
        body = identify(client, photos_of(synth_crops, NEVER_ENROLLED[0])[0]).json()
    assert body["novel"] is True and body["ambiguous"] is False
