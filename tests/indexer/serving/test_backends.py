"""What `auto` serves: the selection rule on the evaluation record shipped beside the weights."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from indexer.serving.backends import (
    OPTIONAL_CONDITIONS,
    SELECTION_CONDITIONS,
    SHIPPED_WEIGHTS_DIR,
    auto_choice,
    choose_descriptor,
    load_selection,
    resolve_backend,
    resolve_descriptors,
    served_selection,
    share_of_error,
    split_descriptor,
)
from indexer.serving.status import fusion_cost_status, registry_status


def record_of(maps: dict[str, dict[str, tuple[float, float]]], model_ids: dict[str, str] | None = None) -> dict:
    """A selection record: {candidate: {condition: (candidate GV mAP, sift GV mAP)}}."""
    return {"candidates": {name: {"model_id": (model_ids or {}).get(name),
                                  "conditions": {c: {"map": ours, "sift_map": sift}
                                                 for c, (ours, sift) in rows.items()}}
                           for name, rows in maps.items()}}


LEADS_EVERYWHERE = {"standard": (0.93, 0.90), "harsh": (0.80, 0.72), "held_out_family": (0.70, 0.67)}


def test_a_descriptor_leading_sift_under_every_condition_is_served():
    choice = auto_choice(record_of({"deepbark": LEADS_EVERYWHERE}))
    assert choice.descriptor == "deepbark"
    assert "leads sift under every selection condition" in choice.reason


def test_losing_to_sift_under_one_condition_serves_sift_and_says_where():
    maps = dict(LEADS_EVERYWHERE, harsh=(0.662, 0.717))
    choice = auto_choice(record_of({"deepbark": maps}))
    assert choice.descriptor == "sift"
    assert choice.reason == "deepbark does not lead sift under harsh light (0.662 vs 0.717)"


def test_a_tie_with_sift_is_not_a_lead():
    choice = auto_choice(record_of({"deepbark": dict(LEADS_EVERYWHERE, standard=(0.9, 0.9))}))
    assert choice.descriptor == "sift"


@pytest.mark.parametrize("missing", SELECTION_CONDITIONS)
def test_a_condition_missing_from_the_record_serves_sift(missing):
    maps = {c: v for c, v in LEADS_EVERYWHERE.items() if c != missing}
    choice = auto_choice(record_of({"deepbark": maps}))
    assert choice.descriptor == "sift"
    assert "was not measured" in choice.reason


NO_SIFT_FIGURE = {"candidates": {"deepbark": {"conditions": {c: {"map": 0.9} for c in SELECTION_CONDITIONS}}}}


@pytest.mark.parametrize("record", [None, {}, {"candidates": {}}, {"candidates": "deepbark"}, NO_SIFT_FIGURE])
def test_no_record_or_an_incomplete_one_serves_sift(record):
    assert auto_choice(record).descriptor == "sift"


def test_of_several_leaders_the_one_with_the_largest_smallest_lead_is_served():
    narrow = {"standard": (0.99, 0.90), "harsh": (0.73, 0.72), "held_out_family": (0.90, 0.67)}
    choice = auto_choice(record_of({"deepbark": narrow, "squeezebark": LEADS_EVERYWHERE}))
    assert choice.descriptor == "squeezebark"


def test_the_shipped_record_is_read_by_the_rule():
    record = load_selection()
    assert record is not None, "models/weights/selection.json is shipped"
    assert set(SELECTION_CONDITIONS) <= {c for e in record["candidates"].values() for c in e["conditions"]}
    choice = choose_descriptor("auto")
    assert choice == auto_choice(record)
    assert record["chosen"]["descriptor"] == choice.descriptor
    served = resolve_descriptors("auto")
    names = [served.backend.name] + ([served.companion.name] if served.companion is not None else [])
    assert "+".join(names) == choice.descriptor


def test_a_named_descriptor_is_served_as_named(tmp_path):
    assert choose_descriptor("deepbark", tmp_path).descriptor == "deepbark"
    assert resolve_backend("sift", weights_dir=tmp_path).name == "sift"


def test_auto_serves_the_leader_of_a_record_beside_other_weights(tmp_path):
    for name in ("deepbark.int8.onnx", "deepbark.json"):
        shutil.copy(SHIPPED_WEIGHTS_DIR / name, tmp_path / name)
    model_id = resolve_backend("deepbark", weights_dir=tmp_path).model_id
    (tmp_path / "selection.json").write_text(json.dumps(record_of({"deepbark": LEADS_EVERYWHERE},
                                                                  {"deepbark": model_id})))
    backend = resolve_backend("auto", weights_dir=tmp_path)
    assert backend.model_id == model_id
    assert served_selection("auto", backend.model_id, tmp_path).startswith("deepbark leads sift")


def test_a_record_of_other_weights_is_not_evidence_for_these(tmp_path):
    shutil.copy(SHIPPED_WEIGHTS_DIR / "deepbark.int8.onnx", tmp_path / "deepbark.int8.onnx")
    (tmp_path / "selection.json").write_text(json.dumps(record_of({"deepbark": LEADS_EVERYWHERE},
                                                                  {"deepbark": "deepbark-int8:000000000000"})))
    backend = resolve_backend("auto", weights_dir=tmp_path)
    assert backend.name == "sift"
    assert "not the deepbark weights present" in served_selection("auto", backend.model_id, tmp_path)


def test_an_unreadable_record_serves_sift(tmp_path):
    (tmp_path / "selection.json").write_text("{not json")
    assert load_selection(tmp_path) is None
    assert choose_descriptor("auto", tmp_path).descriptor == "sift"


def test_a_fusion_names_sift_and_its_learned_companion():
    assert split_descriptor("sift+deepbark") == ("sift", "deepbark")
    assert split_descriptor("deepbark") == ("deepbark", None)
    with pytest.raises(ValueError, match="unknown fusion"):
        split_descriptor("deepbark+sift")
    served = resolve_descriptors("sift+deepbark")
    assert served.backend.name == "sift" and served.companion.name == "deepbark"
    assert served.learned is served.companion
    assert resolve_backend("sift+deepbark").name == "sift"  # the BoW and the index are SIFT's


def test_auto_serves_a_fusion_that_leads_sift_everywhere_with_the_weights_it_measured(tmp_path):
    for name in ("deepbark.int8.onnx", "deepbark.json"):
        shutil.copy(SHIPPED_WEIGHTS_DIR / name, tmp_path / name)
    model_id = resolve_backend("deepbark", weights_dir=tmp_path).model_id
    behind = {"standard": (0.89, 0.90), "harsh": (0.80, 0.72), "held_out_family": (0.70, 0.67)}
    (tmp_path / "selection.json").write_text(json.dumps(record_of(
        {"deepbark": behind, "sift+deepbark": LEADS_EVERYWHERE},
        {"deepbark": model_id, "sift+deepbark": model_id})))
    served = resolve_descriptors("auto", weights_dir=tmp_path)
    assert (served.backend.name, served.companion.model_id) == ("sift", model_id)
    assert served_selection("auto", served.companion.model_id, tmp_path).startswith("sift+deepbark leads sift")


def test_a_fusion_record_of_other_weights_serves_sift_alone(tmp_path):
    shutil.copy(SHIPPED_WEIGHTS_DIR / "deepbark.int8.onnx", tmp_path / "deepbark.int8.onnx")
    (tmp_path / "selection.json").write_text(json.dumps(record_of(
        {"sift+deepbark": LEADS_EVERYWHERE}, {"sift+deepbark": "deepbark-int8:000000000000"})))
    served = resolve_descriptors("auto", weights_dir=tmp_path)
    assert served.backend.name == "sift" and served.companion is None


def test_a_lead_is_the_share_of_sift_s_remaining_error_closed():
    assert share_of_error(0.990, 0.977) == pytest.approx(0.565, abs=1e-3)
    assert share_of_error(0.90, 0.90) == 0.0 and share_of_error(0.85, 0.90) < 0
    choice = auto_choice(record_of({"deepbark": LEADS_EVERYWHERE}))
    assert "standard 30%, harsh 29%, held-out family 9% (smallest 9%)" in choice.reason


def test_a_lead_below_the_record_s_minimum_share_serves_sift():
    record = record_of({"deepbark": LEADS_EVERYWHERE}) | {"min_share_of_error": {"held_out_family": 0.30}}
    choice = auto_choice(record)
    assert choice.descriptor == "sift"
    assert "closes 9% of sift's remaining error on a bark family held out of training, not more than 30%" in choice.reason


def test_the_held_out_generator_is_judged_once_the_record_measured_it():
    assert OPTIONAL_CONDITIONS == ("held_out_generator",)
    behind = dict(LEADS_EVERYWHERE, held_out_generator=(0.84, 0.85))
    choice = auto_choice(record_of({"deepbark": behind}))
    assert choice.descriptor == "sift"
    assert "does not lead sift on bark of a generator held out of training (0.840 vs 0.850)" in choice.reason
    ahead = auto_choice(record_of({"deepbark": dict(LEADS_EVERYWHERE, held_out_generator=(0.90, 0.85))}))
    assert ahead.descriptor == "deepbark" and "held-out generator 33%" in ahead.reason
    measured = record_of({"deepbark": LEADS_EVERYWHERE}) | {"runs": {"held_out_generator": {}}}
    assert "was not measured on bark of a generator" in auto_choice(measured).reason


def _costed(ratio: float, served_p50: float, sift_p50: float = 400.0) -> dict:
    return record_of({"sift+deepbark": LEADS_EVERYWHERE}) | {"cost": {
        "descriptor": "sift+deepbark", "ratio": ratio, "budget_ratio": 1.15, "sift_p50_ms": sift_p50,
        "served_p50_ms": served_p50, "time_budget_ms": 500.0, "cpu": "test"}}


def test_the_choice_states_the_fusion_s_cost_against_its_budget():
    within = auto_choice(_costed(1.10, 440.0))
    assert within.descriptor == "sift+deepbark"
    assert within.reason.endswith("it costs 1.10× sift's identify time, within the 1.15× budget")
    over = auto_choice(_costed(1.60, 480.0, 300.0))
    assert over.descriptor == "sift+deepbark" and "over the 1.15× budget" in over.reason
    slow = auto_choice(_costed(1.60, 640.0))
    assert slow.descriptor == "sift" and "over the 500 ms time budget (p50 640 ms; sift 400 ms)" in slow.reason


def test_readiness_shows_the_record_s_cost_of_the_served_fusion(tmp_path):
    (tmp_path / "selection.json").write_text(json.dumps(_costed(1.6, 480.0, 300.0)))
    cost = fusion_cost_status("sift+deepbark", tmp_path)
    assert cost["ratio"] == 1.6 and cost["budget_ratio"] == 1.15 and cost["within_budget"] is False
    assert (cost["served_p50_ms"], cost["sift_p50_ms"]) == (480.0, 300.0)
    assert fusion_cost_status("sift", tmp_path) is None
    assert fusion_cost_status("sift+squeezebark", tmp_path) is None


def test_readiness_shows_the_record_s_registry_figures_of_the_served_descriptor(tmp_path):
    from indexer.pipeline.selection import read_registry

    committed = Path(__file__).resolve().parents[3] / "docs" / "eval" / "registry"
    registry = read_registry(sorted(committed.glob("*.json")))
    (tmp_path / "selection.json").write_text(json.dumps({"registry": registry}))
    for name in ("sift", "sift+deepbark"):
        figures = registry_status(name, tmp_path)
        row, sift = registry["sizes"]["10000"][name], registry["sizes"]["10000"]["sift"]
        assert (figures["photos"], figures["right"], figures["sift_right"]) == (10_000, row["right"], sift["right"])
        assert figures["p50_ms"] == row["p50_ms"] and figures["within_budget"] is (row["p50_ms"] <= 500.0)
        assert figures["target_size_measured"] is False and "100000 photos not measured" in figures["says"]
        assert figures["targets_met"]["right"]["target"] == 0.95
    assert registry_status("sift+squeezebark", tmp_path) is None
    assert registry_status("sift", tmp_path / "absent") is None
