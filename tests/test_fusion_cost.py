"""`benchmarks/fusion_cost.py` on a small fused database: SIFT and each companion plan answer every
query, their stages are timed side by side, the last line states the served plan's cost, and a
database without the companion's rows is refused."""

from __future__ import annotations

import json

import pytest

from benchmarks.fusion_cost import STAGES, Bench, main, parse_plan, time_plans
from indexer.core.imageio import read_image, read_mask
from indexer.core.signatures import compute_signature
from indexer.core.vocabulary import train_vocabulary
from indexer.pipeline.demo import demo_signature_conf
from indexer.pipeline.photos import crop_synth_dataset, discover_photos
from indexer.pipeline.selection import cli as select_cli
from indexer.serving.backends import resolve_descriptors
from indexer.serving.catalogue_edits import get_or_create_surface, get_or_create_tree
from indexer.serving.identifier import Identifier
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.database import Store, default_database_url

SURFACE = "RP-tree-1_frame-1"


def fused_data_dir(synth_small, root, *, with_companion: bool):
    items = [i for i in discover_photos(crop_synth_dataset(synth_small, root / "crops", progress=False),
                                        progress=False) if i.surface_label == SURFACE]
    data_dir = root / "data"
    store = Store(default_database_url(data_dir), data_dir)
    try:
        served = resolve_descriptors("sift+deepbark")
        conf = demo_signature_conf("sift")
        loaded = [(i, read_image(i.path), read_mask(i.mask_path)) for i in items[:4]]
        descriptors = [compute_signature(image, mask, served.backend, conf).descriptors for _, image, mask in loaded]
        save_vocabulary(store, train_vocabulary(descriptors, k=16, seed=0, descriptor_model=served.backend.model_id),
                        signature_conf=conf)
        identifier = Identifier.open(store, backend=served.backend,
                                     companion=served.companion if with_companion else None)
        with store.session() as session:
            surface = get_or_create_surface(session, get_or_create_tree(session, "RP-tree-1"), SURFACE).id
        for item, image, mask in loaded:
            identifier.enroll_image(surface, item.path.read_bytes(), item.path.name, image=image, mask=mask)
    finally:
        store.dispose()
    return data_dir, [i.path for i in items[4:5]]


def test_sift_and_every_companion_plan_are_timed_per_stage_on_one_database(synth_small, tmp_path):
    data_dir, photos = fused_data_dir(synth_small, tmp_path, with_companion=True)
    bench = Bench(data_dir, None)
    try:
        plans = ["full/ort2", "k40+s2+thread"]
        result = time_plans(bench, [p.read_bytes() for p in photos], plans, 1)
    finally:
        bench.close()
    for name in ("sift", *plans):
        assert set(STAGES) <= set(result[name])
        assert result[name]["total"]["p50_ms"] > 0
    for name in plans:
        assert result[name]["ratio_p50"] == pytest.approx(result[name]["total"]["p50_ms"]
                                                          / result["sift"]["total"]["p50_ms"])
        assert result[name]["same_first_tree_as_sift"] == "1/1"
    assert result["full/ort2"]["companion"]["p50_ms"] > 0


def test_a_plan_names_its_companion_limits_and_onnxruntime_threads():
    from indexer.serving.companion import COMPANION_PLAN, CompanionPlan

    assert parse_plan("k150+s10+thread/ort2") == (CompanionPlan(150, 10, True), 2)
    assert parse_plan("full") == (CompanionPlan(), 1)
    assert parse_plan("served") == (COMPANION_PLAN, 1)
    with pytest.raises(SystemExit, match="unknown plan token"):
        parse_plan("k150+fast")


def test_the_last_line_states_both_p50s_the_ratio_and_the_fusion(synth_small, tmp_path, capsys):
    data_dir, photos = fused_data_dir(synth_small, tmp_path, with_companion=True)
    out = tmp_path / "cost.json"
    assert main([str(data_dir), *map(str, photos), "--plans", "served", "--repeats", "1", "--out", str(out)]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    summary = json.loads(out.read_text())["summary"]
    assert last == (f"fusion_cost sift_p50_ms={summary['sift_p50_ms']:.0f} served_p50_ms={summary['served_p50_ms']:.0f} "
                    f"ratio={summary['ratio']:.2f} descriptor=sift+deepbark")
    assert summary["budget_ratio"] == 1.15
    record = tmp_path / "selection.json"
    conditions = {c: {"map": 0.95, "sift_map": 0.90} for c in ("standard", "harsh", "held_out_family")}
    record.write_text(json.dumps({"candidates": {"sift+deepbark": {"model_id": None, "conditions": conditions}}}))
    assert select_cli(["--fusion-cost", str(out), "--update", str(record)]) == 0
    updated = json.loads(record.read_text())
    assert updated["cost"]["ratio"] == round(summary["ratio"], 3) and updated["cost"]["budget_ratio"] == 1.15
    reason = updated["chosen"]["reason"]
    if summary["served_p50_ms"] > 500 >= summary["sift_p50_ms"]:  # this machine's times: the rule rules it out
        assert "sift+deepbark is over the 500 ms time budget" in reason, reason
    else:
        words = "within" if updated["cost"]["ratio"] <= 1.15 else "over"
        assert reason.endswith(f"× sift's identify time, {words} the 1.15× budget"), reason


def test_a_database_without_the_companion_s_rows_is_refused(synth_small, tmp_path):
    data_dir, _ = fused_data_dir(synth_small, tmp_path, with_companion=False)
    with pytest.raises(SystemExit, match="not a fused database"):
        Bench(data_dir, None)
