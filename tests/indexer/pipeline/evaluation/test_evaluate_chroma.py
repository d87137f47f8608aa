"""`barkid eval --descriptor sift-chroma` on synth_small: the colour photos reach the chromaticity
channel (the report's conf says so) and the descriptor retrieves far above chance (a random
ranking's mAP is about the share of relevant photos)."""

from __future__ import annotations

import json

from indexer.pipeline.evaluation.evaluate import cli


def test_eval_runs_sift_chroma_on_its_channel_and_beats_chance(synth_small, tmp_path):
    out = tmp_path / "report"
    assert cli([str(synth_small), "--descriptor", "sift-chroma", "--scoring", "bow,gv", "--k", "50",
                "--out", str(out), "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    (described,) = report["descriptors"]
    assert described["signature_conf"]["channel"] == "red-chromaticity"
    assert described["model_id"].startswith("sift-chroma:opencv-")
    gv = next(r["summary"] for r in report["main"] if r["scoring"] == "gv")
    chance = gv["n_relevant"] / gv["n_scores"]
    assert gv["n_queries"] > 0 and gv["map"] > 0.8 > chance + 0.25, (gv["map"], chance)
    assert "SIFT-chroma" in (out / "report.md").read_text()
