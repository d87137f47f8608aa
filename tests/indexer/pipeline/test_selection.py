"""`barkid select`: the selection record written from real `barkid eval` reports, and read back
by `auto`'s rule."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from indexer.pipeline.evaluation.evaluate import cli as eval_cli
from indexer.pipeline.selection import cli as select_cli
from indexer.pipeline.selection import portable_text
from indexer.serving.backends import SELECTION_CONDITIONS, auto_choice, choose_descriptor
from indexer.serving.defaults import GV_SIMILARITY_TOLERANCE


@pytest.fixture(scope="module")
def service_gv_report(synth_small, tmp_path_factory) -> Path:
    """A real service-GV evaluation of SIFT and SqueezeBark, and of their fusion, on synth_small."""
    out = tmp_path_factory.mktemp("select") / "eval"
    argv = [str(synth_small), "--descriptor", "sift,squeezebark", "--fusion", "sift+squeezebark", "--scoring", "gv",
            "--gv-alpha", "10", "--gv-rho", "0.2", "--k", "100", "--max-surfaces", "4", "--out", str(out), "--quiet"]
    assert eval_cli(argv) == 0
    return out / "report.json"


def test_the_record_holds_each_condition_s_gv_maps_beside_sift_s_and_the_rule_s_choice(service_gv_report, synth_small,
                                                                                     tmp_path):
    target = tmp_path / "weights" / "selection.json"
    assert select_cli(["--standard", str(service_gv_report), "--harsh", str(service_gv_report),
                       "--held-out-family", str(service_gv_report), "--family", "lenticel",
                       "--out", str(target)]) == 0
    record = json.loads(target.read_text())
    report = json.loads(service_gv_report.read_text())
    maps = {r["descriptor"]: r["summary"]["map"] for r in report["main"] if r["scoring"] == "gv"}
    entry = record["candidates"]["squeezebark"]
    assert set(entry["conditions"]) == set(SELECTION_CONDITIONS)
    for row in entry["conditions"].values():
        assert row["map"] == pytest.approx(maps["squeezebark"], abs=1e-4)
        assert row["sift_map"] == pytest.approx(maps["sift"], abs=1e-4)
    assert entry["conditions"]["held_out_family"]["family"] == "lenticel"
    assert entry["model_id"] == next(d["model_id"] for d in report["descriptors"] if d["descriptor"] == "squeezebark")
    assert record["runs"]["harsh"]["command"] == portable_text(report["command"])
    rendered = json.loads((synth_small / "manifest.json").read_text())
    assert record["runs"]["standard"]["rendered"]["seed"] == rendered["seed"]
    choice = auto_choice(record)
    assert record["chosen"] == {"descriptor": choice.descriptor, "reason": choice.reason}
    assert choose_descriptor("auto", target.parent) == choice


def test_a_fusion_enters_the_record_by_the_score_the_service_serves_for_it(service_gv_report, tmp_path):
    target = tmp_path / "selection.json"
    assert select_cli(["--standard", str(service_gv_report), "--harsh", str(service_gv_report),
                       "--held-out-family", str(service_gv_report), "--out", str(target)]) == 0
    record = json.loads(target.read_text())
    report = json.loads(service_gv_report.read_text())
    fused = {r["scoring"]: r["summary"]["map"] for r in report["main"] if r["descriptor"] == "sift+squeezebark"}
    assert {"union_gv", "sum_gv", "calibrated_gv"} <= set(fused)
    entry = record["candidates"]["sift+squeezebark"]
    assert all(row["map"] == pytest.approx(fused["sum_gv"], abs=1e-4) for row in entry["conditions"].values())
    assert entry["model_id"] == next(d["model_id"] for d in report["descriptors"] if d["descriptor"] == "squeezebark")


def test_a_report_not_scored_with_the_service_gv_is_refused(service_gv_report, tmp_path, capsys):
    report = json.loads(service_gv_report.read_text())
    report["conf"]["gv_alpha"], report["conf"]["gv_rho"] = 15, 0.33
    thesis = tmp_path / "thesis.json"
    thesis.write_text(json.dumps(report))
    target = tmp_path / "selection.json"
    assert select_cli(["--standard", str(thesis), "--out", str(target)]) == 2
    assert "the service scores with" in capsys.readouterr().err
    assert not target.exists()


def _with_tolerance(report_path: Path, tolerance: float | None, out: Path) -> Path:
    """A copy of the report as if it had been run with `--similarity-tolerance tolerance`."""
    report = json.loads(report_path.read_text())
    report["conf"]["similarity_tolerance"] = tolerance
    out.write_text(json.dumps(report))
    return out


def test_a_fusion_measured_with_the_similarity_check_enters_by_its_union_row(service_gv_report, tmp_path):
    checked = _with_tolerance(service_gv_report, GV_SIMILARITY_TOLERANCE, tmp_path / "checked.json")
    target = tmp_path / "selection.json"
    assert select_cli(["--standard", str(checked), "--harsh", str(checked), "--held-out-family", str(checked),
                       "--out", str(target)]) == 0
    record = json.loads(target.read_text())
    fused = {r["scoring"]: r["summary"]["map"] for r in json.loads(checked.read_text())["main"]
             if r["descriptor"] == "sift+squeezebark"}
    entry = record["candidates"]["sift+squeezebark"]
    assert all(row["map"] == pytest.approx(fused["union_gv"], abs=1e-4) for row in entry["conditions"].values())
    assert record["scoring"]["similarity_tolerance"] == GV_SIMILARITY_TOLERANCE


def test_reports_with_another_or_mixed_similarity_tolerances_are_refused(service_gv_report, tmp_path, capsys):
    target = tmp_path / "selection.json"
    other = _with_tolerance(service_gv_report, 0.05, tmp_path / "other.json")
    assert select_cli(["--standard", str(other), "--out", str(target)]) == 2
    assert "the service checks at" in capsys.readouterr().err
    checked = _with_tolerance(service_gv_report, GV_SIMILARITY_TOLERANCE, tmp_path / "checked.json")
    assert select_cli(["--standard", str(checked), "--harsh", str(service_gv_report), "--out", str(target)]) == 2
    assert "different --similarity-tolerance" in capsys.readouterr().err
    assert not target.exists()


def test_a_file_that_is_not_an_eval_report_is_refused(tmp_path, capsys):
    bogus = tmp_path / "report.json"
    bogus.write_text("[1, 2]")
    assert select_cli(["--harsh", str(bogus), "--out", str(tmp_path / "selection.json")]) == 2
    assert "not a barkid eval report" in capsys.readouterr().err


def _leading_record() -> dict:
    conditions = {c: {"map": 0.95, "sift_map": 0.90} for c in SELECTION_CONDITIONS}
    return {"candidates": {"sift+deepbark": {"model_id": "deepbark-int8:abc", "conditions": conditions}}}


def _registry_result(path: Path, name: str, right: float, p50: float, photos: int = 10_000) -> Path:
    path.write_text(json.dumps({"photos": photos, "descriptor": name, "served_descriptor": name, "prefilter": "votes",
                                "right": right, "novel": 1.0, "recall200": 0.99, "p50_ms": p50, "p95_ms": p50 * 1.5,
                                "test_queries": 240, "novel_queries": 220, "machine": {"cpu": "test"}}))
    return path


def test_at_registry_size_a_candidate_must_find_the_right_tree_as_often_as_sift(tmp_path, capsys):
    record = tmp_path / "selection.json"
    record.write_text(json.dumps(_leading_record()))
    assert auto_choice(_leading_record()).descriptor == "sift+deepbark"
    results = [_registry_result(tmp_path / "s.json", "sift", 0.90, 400),
               _registry_result(tmp_path / "f.json", "sift+deepbark", 0.85, 450)]
    assert select_cli(["--registry", *map(str, results), "--update", str(record)]) == 0
    updated = json.loads(record.read_text())
    assert updated["registry"]["photos"] == 10_000
    assert updated["chosen"]["descriptor"] == "sift"
    assert "right tree less often" in updated["chosen"]["reason"]
    assert "auto serves sift" in capsys.readouterr().out


def test_at_registry_size_a_candidate_over_the_time_budget_loses_to_sift_within_it(tmp_path):
    record = tmp_path / "selection.json"
    record.write_text(json.dumps(_leading_record()))
    results = [_registry_result(tmp_path / "s.json", "sift", 0.90, 400),
               _registry_result(tmp_path / "f.json", "sift+deepbark", 0.95, 900)]
    assert select_cli(["--registry", *map(str, results), "--update", str(record)]) == 0
    assert "time budget" in json.loads(record.read_text())["chosen"]["reason"]
    assert select_cli(["--registry", *map(str, results), "--update", str(record), "--time-budget-ms", "1000"]) == 0
    chosen = json.loads(record.read_text())["chosen"]
    assert chosen["descriptor"] == "sift+deepbark" and "registry photos" in chosen["reason"]


def test_registry_results_without_sift_at_one_size_are_refused(tmp_path, capsys):
    record = tmp_path / "selection.json"
    record.write_text(json.dumps(_leading_record()))
    results = [_registry_result(tmp_path / "s.json", "sift", 0.90, 400, photos=1000),
               _registry_result(tmp_path / "f.json", "sift+deepbark", 0.95, 450)]
    assert select_cli(["--registry", *map(str, results), "--update", str(record)]) == 2
    assert "no gallery size" in capsys.readouterr().err


REGISTRY_RESULTS = Path(__file__).resolve().parents[3] / "docs" / "eval" / "registry"


def _committed_registry(folder: Path, changes: dict[str, dict] | None = None) -> list[Path]:
    """Copies of the committed `benchmarks/registry.py` results (every size, descriptor and
    pre-filter) in `folder`; `changes`: {file name: fields to overwrite in its copy}."""
    folder.mkdir(parents=True, exist_ok=True)
    copies = []
    for path in sorted(REGISTRY_RESULTS.glob("*.json")):
        result = json.loads(path.read_text()) | (changes or {}).get(path.name, {})
        (folder / path.name).write_text(json.dumps(result))
        copies.append(folder / path.name)
    return copies


def test_the_registry_section_holds_every_size_and_descriptor_of_the_served_prefilter_and_the_targets(tmp_path,
                                                                                                      capsys):
    record = tmp_path / "selection.json"
    record.write_text(json.dumps(_leading_record()))
    results = sorted(REGISTRY_RESULTS.glob("*.json"))
    assert select_cli(["--registry", *map(str, results), "--update", str(record)]) == 0
    registry = json.loads(record.read_text())["registry"]
    measured = {(r["photos"], r["served_descriptor"]): r for r in map(json.loads, map(Path.read_text, results))
                if r["prefilter"] == "votes"}
    assert set(registry["sizes"]) == {"1000", "10000"} and registry["photos"] == 10_000
    for (photos, name), result in measured.items():
        row = registry["sizes"][str(photos)][name]
        assert [row[k] for k in ("right", "novel", "recall200", "p50_ms", "p95_ms")] == \
            [result[k] for k in ("right", "novel", "recall200", "p50_ms", "p95_ms")]
        assert row["prefilter"] == "votes" and row["result"].startswith("docs/eval/registry/")
    assert registry["targets"] == {"photos": 100_000, "right": 0.95, "novel": 0.99, "recall200": 0.98,
                                   "p50_ms": 500.0, "p95_ms": 800.0}
    for name in ("sift", "sift+deepbark"):
        met = registry["targets_met"][name]
        assert met["photos"] == 10_000 and met["target_size_measured"] is False
        assert "100000 photos were not measured" in met["says"]
        assert met["right"] == {"value": measured[(10_000, name)]["right"], "target": 0.95,
                                "met": measured[(10_000, name)]["right"] >= 0.95}
    out = capsys.readouterr().out
    assert "registry   10000 photos" in out and "100000 photos were not measured" in out


def test_the_served_choice_states_the_registry_figures_and_the_time_budget(tmp_path):
    record = tmp_path / "selection.json"
    record.write_text(json.dumps(_leading_record()))
    assert select_cli(["--registry", *map(str, sorted(REGISTRY_RESULTS.glob("*.json"))), "--update", str(record)]) == 0
    updated = json.loads(record.read_text())
    fused = updated["registry"]["sizes"]["10000"]["sift+deepbark"]
    sift = updated["registry"]["sizes"]["10000"]["sift"]
    assert fused["right"] >= sift["right"]  # the committed figures: the fusion holds at 10,000 photos
    reason = updated["chosen"]["reason"]
    assert updated["chosen"]["descriptor"] == "sift+deepbark"
    assert (f"among 10000 registry photos sift+deepbark finds the right tree for {fused['right']:.3f}" in reason
            and f"(sift {sift['right']:.3f})" in reason)
    words = "within" if fused["p50_ms"] <= 500 else "over"
    assert f"p50 {fused['p50_ms']:.0f} ms, {words} the 500 ms time budget (100000 photos not measured)" in reason


def test_a_candidate_that_loses_the_right_tree_to_sift_at_the_largest_registry_size_is_not_served(tmp_path):
    record = tmp_path / "selection.json"
    record.write_text(json.dumps(_leading_record()))
    sift_right = json.loads((REGISTRY_RESULTS / "10000-sift-votes.json").read_text())["right"]
    results = _committed_registry(tmp_path / "results", {"10000-auto-votes.json": {"right": sift_right - 0.01}})
    assert select_cli(["--registry", *map(str, results), "--update", str(record)]) == 0
    updated = json.loads(record.read_text())
    fused_small = updated["registry"]["sizes"]["1000"]["sift+deepbark"]
    assert fused_small["right"] > updated["registry"]["sizes"]["1000"]["sift"]["right"]  # leads at 1,000 photos
    chosen = updated["chosen"]
    assert chosen["descriptor"] == "sift"
    assert (f"sift+deepbark finds the right tree less often than sift among 10000 registry photos "
            f"({sift_right - 0.01:.3f} vs {sift_right:.3f}; p50 1086 ms against the 500 ms time budget)") in chosen["reason"]
    assert "sift: among 10000 registry photos sift finds the right tree" in chosen["reason"]
    assert chosen["descriptor"] == auto_choice(updated).descriptor


def test_registry_results_of_different_galleries_at_one_size_or_twice_the_same_run_are_refused(tmp_path, capsys):
    record = tmp_path / "selection.json"
    record.write_text(json.dumps(_leading_record()))
    other = _committed_registry(tmp_path / "other", {"10000-auto-votes.json": {"gallery_seed": 1}})
    assert select_cli(["--registry", *map(str, other), "--update", str(record)]) == 2
    assert "galleries of different seeds" in capsys.readouterr().err
    twice = [*_committed_registry(tmp_path / "a"), tmp_path / "a" / "10000-sift-votes.json"]
    assert select_cli(["--registry", *map(str, twice), "--update", str(record)]) == 2
    assert "a second votes result of sift at 10000 photos" in capsys.readouterr().err
    assert json.loads(record.read_text()) == _leading_record()


def test_registry_results_of_one_size_whose_votes_searched_different_spaces_are_refused(tmp_path, capsys):
    record = tmp_path / "selection.json"
    record.write_text(json.dumps(_leading_record()))
    mixed = _committed_registry(tmp_path / "mixed", {"10000-auto-votes.json": {"vote_space": "rootsift"}})
    assert select_cli(["--registry", *map(str, mixed), "--update", str(record)]) == 2
    assert "voted in different spaces ['raw', 'rootsift']" in capsys.readouterr().err
    assert json.loads(record.read_text()) == _leading_record()
    alike = _committed_registry(tmp_path / "alike")  # results from before vote spaces: the raw one
    assert select_cli(["--registry", *map(str, alike), "--update", str(record)]) == 0
    assert json.loads(record.read_text())["registry"]["vote_space"] == "raw"


def _strings(value):
    if isinstance(value, str):
        yield value
    elif isinstance(value, dict):
        for item in value.values():
            yield from _strings(item)
    elif isinstance(value, list):
        for item in value:
            yield from _strings(item)


@pytest.mark.parametrize("under_data_root", [True, False])
def test_no_path_the_record_holds_is_absolute(service_gv_report, tmp_path, monkeypatch, under_data_root):
    if under_data_root:
        monkeypatch.setenv("BARKID_DATA_ROOT", str(service_gv_report.parents[2]))
    target = tmp_path / "selection.json"
    results = _committed_registry(service_gv_report.parent / "registry" if under_data_root else tmp_path / "registry")
    assert select_cli(["--standard", str(service_gv_report), "--harsh", str(service_gv_report),
                       "--held-out-family", str(service_gv_report), "--registry", *map(str, results),
                       "--out", str(target)]) == 0
    record = json.loads(target.read_text())
    words = [w for text in _strings(record) for w in text.split()]
    assert words and not [w for w in words if w.startswith("/") and len(w) > 1]
    registry_paths = [row["result"] for rows in record["registry"]["sizes"].values() for row in rows.values()]
    if under_data_root:
        assert record["runs"]["standard"]["report"].startswith("$BARKID_DATA_ROOT/")
        assert registry_paths and all(p.startswith("$BARKID_DATA_ROOT/") for p in registry_paths)
    else:
        assert record["runs"]["standard"]["report"] == ".../report.json"
        assert registry_paths and all(p.startswith(".../") and p.endswith("-votes.json") for p in registry_paths)


def test_each_condition_states_the_share_of_sift_s_remaining_error_closed(service_gv_report, tmp_path, capsys):
    target = tmp_path / "selection.json"
    assert select_cli(["--standard", str(service_gv_report), "--harsh", str(service_gv_report),
                       "--held-out-family", str(service_gv_report), "--held-out-generator", str(service_gv_report),
                       "--generator", "cellular", "--min-share", "harsh=0.5", "--out", str(target)]) == 0
    record = json.loads(target.read_text())
    for entry in record["candidates"].values():
        assert set(entry["conditions"]) == set(SELECTION_CONDITIONS) | {"held_out_generator"}
        for row in entry["conditions"].values():
            closed = (row["map"] - row["sift_map"]) / max(1 - row["sift_map"], 1e-9)  # SIFT at 1.0: nothing closed
            assert row["share_of_error"] == pytest.approx(closed, abs=1e-3)
        assert entry["conditions"]["held_out_generator"]["generator"] == "cellular"
    assert record["min_share_of_error"]["harsh"] == 0.5 and record["min_share_of_error"]["standard"] == 0.0
    assert "closes" in capsys.readouterr().out
    assert record["chosen"]["descriptor"] == auto_choice(record).descriptor


def test_a_minimum_share_that_is_not_a_share_of_the_error_is_refused(service_gv_report, tmp_path, capsys):
    assert select_cli(["--standard", str(service_gv_report), "--min-share", "harsh=1.5",
                       "--out", str(tmp_path / "s.json")]) == 2
    assert "a share of the error" in capsys.readouterr().err


def test_measuring_conditions_again_replaces_their_figures_and_keeps_the_others(service_gv_report, tmp_path):
    record = tmp_path / "selection.json"
    assert select_cli(["--standard", str(service_gv_report), "--harsh", str(service_gv_report),
                       "--held-out-family", str(service_gv_report), "--family", "blocky", "--out", str(record)]) == 0
    before = json.loads(record.read_text())
    kept = before["candidates"]["squeezebark"]["conditions"]["harsh"] | {"map": 0.5}
    del kept["share_of_error"]  # as a record from before shares were stated holds it
    before["candidates"]["squeezebark"]["conditions"]["harsh"] = kept
    record.write_text(json.dumps(before))
    assert select_cli(["--standard", str(service_gv_report), "--held-out-generator", str(service_gv_report),
                       "--generator", "cellular", "--update", str(record)]) == 0
    after = json.loads(record.read_text())
    conditions = after["candidates"]["squeezebark"]["conditions"]
    assert list(conditions) == ["standard", "harsh", "held_out_family", "held_out_generator"]
    closed = round((0.5 - kept["sift_map"]) / max(1 - kept["sift_map"], 1e-9), 4)
    assert conditions["harsh"] == kept | {"share_of_error": closed}  # not measured again: as it was, its share stated
    assert conditions["standard"] == before["candidates"]["squeezebark"]["conditions"]["standard"]  # same report
    assert conditions["held_out_generator"]["generator"] == "cellular"
    assert conditions["held_out_family"]["family"] == "blocky"
    assert set(after["runs"]) == {"standard", "harsh", "held_out_family", "held_out_generator"}
    assert after["updated"][-1]["conditions"] == ["held_out_generator", "standard"]
    assert after["chosen"]["descriptor"] == auto_choice(after).descriptor


def test_measuring_a_condition_again_with_another_learned_model_is_refused(service_gv_report, tmp_path, capsys):
    record = tmp_path / "selection.json"
    assert select_cli(["--standard", str(service_gv_report), "--harsh", str(service_gv_report),
                       "--held-out-family", str(service_gv_report), "--out", str(record)]) == 0
    other = json.loads(record.read_text())
    other["candidates"]["squeezebark"]["model_id"] = "squeezebark-int8:000000000000"
    record.write_text(json.dumps(other))
    assert select_cli(["--harsh", str(service_gv_report), "--update", str(record)]) == 2
    assert "write a new record from every condition" in capsys.readouterr().err
    assert json.loads(record.read_text()) == other
