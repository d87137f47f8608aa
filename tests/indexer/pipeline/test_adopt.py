"""`barkid adopt`: align → train → export → eval → select → report, end to end on a tiny rendered
set with a tiny step budget (a real run of every step), then the same command again, which skips
every finished step."""

from __future__ import annotations

import json
import os
import shutil

import pytest

from indexer.pipeline.adopt import STEPS, AdoptConf, cli, done, main

TINY = ["--split", "0.34,0.33,0.33", "--steps", "2", "--batch", "16", "--val-every", "1", "--threads", "1"]


@pytest.mark.slow
def test_adopt_runs_every_step_and_a_rerun_skips_them_all(synth_small, tmp_path, capsys):
    photos = tmp_path / "photos"
    shutil.copytree(synth_small, photos, symlinks=False, ignore=shutil.ignore_patterns("distractors"))
    manifest = json.loads((photos / "manifest.json").read_text())
    manifest["distractors"] = []
    (photos / "manifest.json").write_text(json.dumps(manifest))
    out = tmp_path / "out"
    assert cli([str(photos), str(out), *TINY, "--min-test-surfaces", "2"]) == 0
    record = json.loads((out / "selection.json").read_text())
    maps = record["gv_map"]
    assert set(maps) == {"sift", "new", "shipped"} and all(0.0 <= v <= 1.0 for v in maps.values())
    assert record["served"] == (maps["new"] > maps["sift"] and maps["new"] > maps["shipped"])
    assert record["reason"] and record["held_out"]["trees"] and record["training"]["step"] == 2
    assert record["model_ids"]["new"] != record["model_ids"]["shipped"]
    assert (record["serve"] is not None) == record["served"]
    report = (out / "report.md").read_text()
    assert "contact_sheet.html" in report and "run/curve.png" in report and "| new deepbark |" in report
    assert "eval-new/figures/os_pr.png" in report and "eval-shipped/figures/os_pr.png" in report
    first = json.loads((out / "adopt.json").read_text())["runs"][0]
    assert list(first) == list(STEPS) and all(v.startswith("barkid ") for v in first.values())

    capsys.readouterr()
    stamp = os.stat(out / "weights" / "deepbark.onnx").st_mtime_ns
    conf = AdoptConf(split=(0.34, 0.33, 0.33), steps=2, batch=16, val_every=1, threads=1, min_test_surfaces=2)
    again = json.loads(main(conf, photos, out).read_text())
    assert json.loads((out / "adopt.json").read_text())["runs"][1] == {step: "skipped" for step in STEPS}
    assert again["gv_map"] == record["gv_map"] and again["served"] == record["served"]
    assert os.stat(out / "weights" / "deepbark.onnx").st_mtime_ns == stamp


def test_adopt_with_too_few_held_out_trees_is_refused_by_its_settings(tmp_path, capsys):
    assert cli([str(tmp_path / "missing"), str(tmp_path / "out")]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert cli([str(tmp_path), str(tmp_path / "out"), "--split", "0.8,0.2,0"]) == 2
    assert "test trees" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_an_alignment_stopped_before_its_splits_is_not_taken_as_done(tmp_path):
    aligned = tmp_path / "aligned"
    aligned.mkdir()
    (aligned / "alignment.json").write_text("{}")  # stopped after alignment.json, before splits.json
    assert not done("align", AdoptConf(), tmp_path)
    (aligned / "splits.json").write_text("{}")
    assert done("align", AdoptConf(), tmp_path)
