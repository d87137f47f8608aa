"""`barkid eval` end to end on synth_small (aligned by `indexer.pipeline.align`), the dataset layouts it
reads, and its refusal of bad arguments."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from indexer.core.matching import geometric_verification, putative_matches, similarity_check
from indexer.core.signatures import Signature
from indexer.pipeline.evaluation.conf import EvalConf
from indexer.pipeline.evaluation.datasets import DatasetError, load_dataset
from indexer.pipeline.evaluation.evaluate import cli, main
from indexer.pipeline.evaluation.retrieval import score_block

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TABLE_KEYS = ("p_at_1", "r_precision", "map", "auc", "best_f1", "recall_at_25", "recall_at_200")


@pytest.fixture(scope="module")
def eval_run(synth_small, tmp_path_factory) -> Path:
    """One SIFT evaluation of synth_small with every experiment, shared by the tests below."""
    out = tmp_path_factory.mktemp("eval") / "report"
    argv = [str(synth_small), "--descriptor", "sift", "--scoring", "bow,lr,gv", "--k", "100",
            "--out", str(out), "--distractors", "sweep", "--sweep-levels", "0,3,6", "--generalisation",
            "--grid-search", "--grid-split", "train", "--grid-phi", "1,2", "--grid-sigma", "0,2",
            "--grid-queries", "12", "--quiet"]
    assert cli(argv) == 0
    return out


def test_end_to_end_sift_evaluation_writes_its_reports_and_figures(eval_run):
    report = json.loads((eval_run / "report.json").read_text())
    markdown = (eval_run / "report.md").read_text()
    assert report["dataset"]["layout"] == "aligned" and report["dataset"]["distractors"] == 6
    assert "| SIFT | GV |" in markdown and "Table 3.4" in markdown and "Table 3.6" in markdown
    assert {r["scoring"] for r in report["main"]} == {"bow", "lr", "gv"}
    for name in ("os_pr", "us_pr", "roc", "histogram_sift_gv", "histogram_sift_bow", "sweep_sift_os_pr",
                 "generalisation_os_pr"):
        png = eval_run / "figures" / f"{name}.png"
        assert png.read_bytes()[:8] == PNG_MAGIC, name
    assert all((eval_run / f).is_file() for f in report["figures"])


def test_end_to_end_figures_are_in_range_and_beat_chance(eval_run):
    report = json.loads((eval_run / "report.json").read_text())
    for row in report["main"] + report["generalisation"]:
        for key in TABLE_KEYS:
            assert 0.0 <= row["summary"][key] <= 1.0, (row["scoring"], key)
    main_rows = {r["scoring"]: r["summary"] for r in report["main"]}
    n_queries = main_rows["gv"]["n_queries"]
    relevant_per_query = main_rows["gv"]["n_relevant"] / n_queries
    chance = relevant_per_query / (main_rows["gv"]["n_scores"] / n_queries)
    print({s: round(m["p_at_1"], 3) for s, m in main_rows.items()}, "chance", round(chance, 3))
    assert n_queries == 12 * report["dataset"]["test_surfaces"] and relevant_per_query == 11
    for scoring in ("bow", "lr", "gv"):
        assert main_rows[scoring]["p_at_1"] > chance
        assert main_rows[scoring]["auc"] > 0.5
    assert max(main_rows[s]["p_at_1"] for s in ("lr", "gv")) > 0.6
    # The OS-PR curve has the 11 recall levels of the thesis's figures.
    assert len(report["main"][0]["curves"]["os_pr"][0]) == 11


def test_sweep_generalisation_and_grid_are_reported(eval_run):
    report = json.loads((eval_run / "report.json").read_text())
    sweep = report["sweep"][0]
    assert sweep["reached"] == {"bow": 6, "lr": 6, "gv": 6}
    gv = next(r for r in sweep["rows"] if r["scoring"] == "gv")["levels"]
    assert set(gv) == {"0", "3", "6"}
    assert gv["6"]["n_scores"] == gv["0"]["n_scores"] + 6 * gv["0"]["n_queries"]
    # Adding negatives never adds a relevant photo, and mAP cannot improve.
    assert gv["6"]["n_relevant"] == gv["0"]["n_relevant"]
    assert gv["6"]["map"] <= gv["0"]["map"] + 1e-9
    directions = {r["direction"] for r in report["generalisation"]}
    assert directions == {"elm→redpine", "redpine→elm"}
    grid = report["grid"][0]
    assert len(grid["cells"]) == 4 and grid["n_queries"] == 12
    assert {grid["chosen"]["phi"], grid["chosen"]["sigma"]} <= {1.0, 2.0, 0.0}
    used = report["descriptors"][0]
    assert (used["signature_conf"]["phi"], used["signature_conf"]["sigma"]) == (grid["chosen"]["phi"], grid["chosen"]["sigma"])
    assert used["source"].startswith("grid search")


def test_a_rerun_reuses_cached_signatures_and_scores_and_gives_the_same_numbers(eval_run, tmp_path):
    first = json.loads((eval_run / "report.json").read_text())
    conf = EvalConf(descriptors=("sift",), k=100, phi=first["descriptors"][0]["signature_conf"]["phi"],
                    sigma=first["descriptors"][0]["signature_conf"]["sigma"],
                    cache_dir=eval_run / "cache", progress=False)
    again = json.loads(main(conf, eval_run / "aligned", tmp_path / "again").read_text())
    assert again["timing"]["signatures_sift"] < 5.0  # every signature came from the cache
    assert again["timing"]["pairs"] == 0  # and every LR / GV score
    before = {r["scoring"]: r["summary"]["map"] for r in first["main"]}
    after = {r["scoring"]: r["summary"]["map"] for r in again["main"]}
    assert before == pytest.approx(after)


def test_normalise_reaches_every_descriptors_detection_and_the_report(eval_run, tmp_path):
    out = tmp_path / "plain"
    assert cli([str(eval_run / "aligned"), "--descriptor", "sift,rootsift", "--scoring", "bow", "--k", "50",
                "--normalise", "none", "--out", str(out), "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert [d["signature_conf"]["normalise"] for d in report["descriptors"]] == ["none"] * 2
    assert all("--normalise" in d["source"] for d in report["descriptors"])
    preset_run = json.loads((eval_run / "report.json").read_text())["descriptors"][0]
    assert preset_run["signature_conf"]["normalise"] == "clahe:2:8"


def test_datasets_read_both_layouts(eval_run, tmp_path):
    aligned = load_dataset(eval_run / "aligned")
    assert aligned.layout == "aligned" and len(aligned.surfaces) == 6
    assert len(aligned.distractors) == 6 and all(i.mask_path is not None for i in aligned.items)
    splits = json.loads((eval_run / "aligned" / "splits.json").read_text())
    assert aligned.split("test") == sorted(splits["test"])
    assert set(aligned.by_family) == {"elm", "redpine"}
    item = aligned.photos_of(["RP-tree-1_frame-2"])[0]
    assert (item.tree_id, item.family, item.is_distractor) == ("RP-tree-1", "redpine", False)
    # A bare crop folder tree (no splits.json): splits are made here, by surface and per family.
    crops = tmp_path / "crops"
    shutil.copytree(eval_run / "aligned" / "CropDataset", crops)
    tree = load_dataset(crops)
    assert tree.layout == "crops" and len(tree.items) == len(aligned.items)
    assert sorted(sum(tree.splits.values(), [])) == tree.surfaces
    with pytest.raises(DatasetError, match="no <surface_id>/ folders"):
        load_dataset(crops / "distractors")


def test_a_raw_synth_folder_is_not_read_as_crops(synth_small):
    with pytest.raises(DatasetError, match="barkid align"):
        load_dataset(synth_small)


def test_score_block_leaves_the_query_itself_out():
    rng = np.random.default_rng(0)
    sigs = [Signature(np.c_[rng.random((60, 2)) * 300, np.full((60, 1), 4.0), np.zeros((60, 1))].astype(np.float32),
                      rng.random((60, 128)).astype(np.float32), None, "toy") for _ in range(3)]
    scores, = score_block([sigs], [sigs], [("lr", "gv")], EvalConf(progress=False), np.arange(3), progress=False)
    for matrix in scores.values():
        assert np.isnan(np.diag(matrix)).all() and np.isfinite(matrix[~np.eye(3, dtype=bool)]).all()


@pytest.mark.parametrize("tolerance", [None, 0.027])
def test_gv_alone_scores_each_row_in_one_pass_as_pair_by_pair_gv_does(tolerance):
    """GV without LR runs the service's batched GV over a query's row: the same count as the
    per-pair GV (or similarity check) of each pair, and the same as when LR is scored beside it."""
    rng = np.random.default_rng(1)
    xy = rng.random((150, 2)) * 400
    surfaces = rng.standard_normal((2, 150, 128)).astype(np.float32)
    sigs = []
    for k in range(4):  # photos 0, 1 and 2, 3: two surfaces of shifted, noisy copies
        shift, desc = (k % 2) * np.array([25.0, -12.0]), surfaces[k // 2]
        noisy = (desc + 0.3 * rng.standard_normal((150, 128))).astype(np.float32)
        kp = np.c_[xy + shift, np.full((150, 1), 4.0), np.zeros((150, 1))].astype(np.float32)
        sigs.append(Signature(kp, noisy, None, "toy"))
    conf = EvalConf(gv_alpha=10, gv_rho=0.2, similarity_tolerance=tolerance, progress=False)
    alone = score_block([sigs], [sigs], [("gv",)], conf, np.arange(4), progress=False)[0]["gv"]
    beside_lr = score_block([sigs], [sigs], [("lr", "gv")], conf, np.arange(4), progress=False)[0]["gv"]
    np.testing.assert_array_equal(alone, beside_lr)
    for row in range(4):
        for col in range(4):
            if row == col:
                continue
            q, d = sigs[row], sigs[col]
            gv = geometric_verification(q.keypoints, q.descriptors, d.keypoints, d.descriptors, 10, 0.2)
            expected = gv.score if tolerance is None else similarity_check(
                q.keypoints, d.keypoints, gv.pairs, putative_matches(q.descriptors, d.descriptors).pairs,
                tolerance).score
            assert alone[row, col] == expected, (row, col)
    assert alone[0, 1] > 10 and alone[2, 3] > 10 and alone[0, 2] < alone[0, 1]


def test_bad_arguments_end_with_a_message_and_write_nothing(tmp_path, capsys, eval_run):
    out = tmp_path / "out"
    assert cli([str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        cli([str(tmp_path), "--descriptor", "surf", "--out", str(out)])
    assert exit_info.value.code == 2
    assert "--descriptor" in capsys.readouterr().err
    assert cli([str(eval_run / "aligned"), "--split", "nope", "--out", str(out)]) == 2
    assert "no split 'nope'" in capsys.readouterr().err
    assert cli([str(eval_run / "aligned"), "--phi", "0.5", "--out", str(out)]) == 2
    assert "phi" in capsys.readouterr().err
    assert cli([str(eval_run / "aligned"), "--normalise", "clahe:0:8", "--out", str(out)]) == 2
    assert "normalisation" in capsys.readouterr().err
    assert cli([str(eval_run / "aligned"), "--descriptor", "deepbark", "--weights-dir", str(tmp_path),
                "--out", str(out)]) == 3
    assert "weights are missing" in capsys.readouterr().err
    assert not out.exists()


def test_learned_generalisation_takes_each_source_familys_own_model_and_skips_without_one(eval_run, tmp_path):
    """Table 3.5 for a learned descriptor: the model of the source family (here two different
    untrained SqueezeBark exports, one per family), never the all-family one."""
    # torch and the export only here, so that the other evaluation tests run without loading torch
    import torch

    from models.export import export_network
    from models.networks import build_network

    folders = {}
    for seed, family in enumerate(("elm", "redpine")):
        torch.manual_seed(seed)
        folders[family] = tmp_path / family
        export_network(build_network("squeezebark"), folders[family], name="squeezebark",
                       calibration_data=eval_run / "aligned", calibration_patches=32)
    ids = {f: json.loads((folders[f] / "squeezebark.json").read_text())["model_ids"]["int8"] for f in folders}
    assert ids["elm"] != ids["redpine"]
    out = tmp_path / "gen"
    argv = [str(eval_run / "aligned"), "--descriptor", "squeezebark", "--scoring", "lr,gv", "--generalisation",
            "--generalisation-only", "--generalisation-max-surfaces", "2", "--family-weights",
            f"elm={folders['elm']}", f"redpine={folders['redpine']}", "--out", str(out), "--quiet"]
    assert cli(argv) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["main"] == []
    rows = {(r["direction"], r["scoring"]): r for r in report["generalisation"]}
    assert set(rows) == {(d, s) for d in ("elm→redpine", "redpine→elm") for s in ("lr", "gv")}
    assert rows[("elm→redpine", "gv")]["model_id"] == ids["elm"]
    assert rows[("redpine→elm", "gv")]["model_id"] == ids["redpine"]
    assert all(r["query_surfaces"] == 2 for r in rows.values())
    # Only one family's model: the other direction is skipped and the report says why.
    out = tmp_path / "half"
    assert cli(argv[:-5] + [f"elm={folders['elm']}", "--out", str(out), "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert {r["direction"] for r in report["generalisation"]} == {"elm→redpine"}
    assert any("redpine alone" in note for note in report["dataset"]["notes"])
    # --family-weights without --generalisation, and a malformed pair, are refused.
    assert cli([str(eval_run / "aligned"), "--family-weights", f"elm={folders['elm']}", "--out",
                str(tmp_path / "x")]) == 2
    with pytest.raises(SystemExit):
        cli([str(eval_run / "aligned"), "--generalisation", "--family-weights", "elm", "--out", str(tmp_path / "y")])
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
