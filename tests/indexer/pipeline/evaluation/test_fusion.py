"""`barkid eval --fusion A+B`: union GV on two descriptors' matches, the calibrators fit on the
validation split only, and bad --fusion values refused before any work."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from indexer.core.matching import (
    geometric_verification,
    putative_matches,
    similarity_check,
    spatial_neighbours,
    verify_match_union,
)
from indexer.core.signatures import Signature
from indexer.pipeline import align
from indexer.pipeline.evaluation.conf import EvalConf
from indexer.pipeline.evaluation.datasets import load_dataset
from indexer.pipeline.evaluation.evaluate import cli
from indexer.pipeline.evaluation.fusion import combine, fit_calibrator, score_gap
from indexer.pipeline.evaluation.retrieval import score_block

PHOTOS_PER_SURFACE = 3


def _keypoints(xy: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, np.full(len(xy), 4.0), np.zeros(len(xy))]).astype(np.float32)


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    x = rng.standard_normal((n, 128)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _two_descriptor_pair(seed: int):
    """Query and database of 200 keypoints, the database the query shifted by (30, 10) px; descriptor
    A describes the left half of the keypoints alike in both photos (noise elsewhere), B the top
    half, so each finds a part of the true matches and their union more."""
    rng = np.random.default_rng(seed)
    xy_q = rng.random((200, 2)) * 400
    xy_db = xy_q + [30.0, 10.0]
    descriptors = {}
    for name, shared in (("a", xy_q[:, 0] < 200), ("b", xy_q[:, 1] < 200)):
        q = _unit(rng, 200)
        db = _unit(rng, 200)
        db[shared] = q[shared] + 0.05 * _unit(rng, int(shared.sum()))
        descriptors[name] = (q, db)
    return _keypoints(xy_q), _keypoints(xy_db), descriptors


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_union_gv_accepts_at_least_every_match_each_descriptor_accepts(seed):
    kp_q, kp_db, descriptors = _two_descriptor_pair(seed)
    nb_q, nb_db = spatial_neighbours(kp_q, 10), spatial_neighbours(kp_db, 10)
    single, putative = {}, []
    for name, (q, db) in descriptors.items():
        single[name] = geometric_verification(kp_q, q, kp_db, db, 10, 0.2, neighbours_q=nb_q, neighbours_db=nb_db)
        putative.append(putative_matches(q, db).pairs)
    union = verify_match_union(kp_q, kp_db, putative, 10, 0.2, neighbours_q=nb_q, neighbours_db=nb_db)
    accepted = {tuple(p) for p in union.pairs.tolist()}
    for name, matches in single.items():
        assert {tuple(p) for p in matches.pairs.tolist()} <= accepted, name
        assert union.score >= matches.score
    # The two descriptors see different parts of the bark: the union finds more than either.
    assert union.score > max(m.score for m in single.values())
    assert len(accepted) == union.score  # a pair both descriptors found counts once


def test_union_gv_of_one_putative_set_is_that_sets_gv():
    kp_q, kp_db, descriptors = _two_descriptor_pair(3)
    q, db = descriptors["a"]
    alone = geometric_verification(kp_q, q, kp_db, db, 10, 0.2)
    twice = verify_match_union(kp_q, kp_db, [putative_matches(q, db).pairs] * 2, 10, 0.2)
    assert np.array_equal(alone.pairs, twice.pairs)


def test_fused_block_gives_each_descriptors_gv_and_a_union_never_below_either():
    pairs = [_two_descriptor_pair(s) for s in range(3)]
    sig = lambda kp, d, name: Signature(kp, d, None, name)  # noqa: E731
    queries = ([sig(p[0], p[2]["a"][0], "a") for p in pairs], [sig(p[0], p[2]["b"][0], "b") for p in pairs])
    database = ([sig(p[1], p[2]["a"][1], "a") for p in pairs], [sig(p[1], p[2]["b"][1], "b") for p in pairs])
    conf = EvalConf(gv_alpha=10, gv_rho=0.2, progress=False)
    a, b, fused = score_block(queries, database, (("gv",), ("gv",)), conf, progress=False, union=True)
    union = fused["union_gv"]
    assert (union >= np.maximum(a["gv"], b["gv"])).all()
    assert (np.diag(union) > np.diag(np.maximum(a["gv"], b["gv"]))).all()
    assert union.shape == (3, 3)


@pytest.mark.parametrize("tolerance", [None, 0.027])
def test_fused_block_scores_every_pair_as_pair_by_pair_gv_and_the_check_do(tolerance):
    """The block scores a query's row in one batched pass (the service's GV); each entry is what
    GV, the thesis's union GV or the similarity check gives that pair alone."""
    pairs = [_two_descriptor_pair(s) for s in range(4)]
    sig = lambda kp, d, name: Signature(kp, d, None, name)  # noqa: E731
    queries = ([sig(p[0], p[2]["a"][0], "a") for p in pairs], [sig(p[0], p[2]["b"][0], "b") for p in pairs])
    database = ([sig(p[1], p[2]["a"][1], "a") for p in pairs], [sig(p[1], p[2]["b"][1], "b") for p in pairs])
    conf = EvalConf(gv_alpha=10, gv_rho=0.2, similarity_tolerance=tolerance, progress=False)
    a, b, fused = score_block(queries, database, (("gv",), ("gv",)), conf, np.array([1, -1, 0, -1]), progress=False,
                              union=True)
    out = {"a": a, "b": b, "union": fused}
    for row in range(4):
        for col in range(4):
            if (row, col) in ((0, 1), (2, 0)):
                assert np.isnan(out["union"]["union_gv"][row, col]) and np.isnan(out["a"]["gv"][row, col])
                continue
            kq, kd = queries[0][row].keypoints, database[0][col].keypoints
            gv, mutual = [], []
            for side in (0, 1):
                q, d = queries[side][row].descriptors, database[side][col].descriptors
                gv.append(geometric_verification(kq, q, kd, d, 10, 0.2).pairs)
                mutual.append(putative_matches(q, d).pairs)
            if tolerance is None:
                single = [len(g) for g in gv]
                union = verify_match_union(kq, kd, mutual, 10, 0.2).score
            else:
                single = [similarity_check(kq, kd, g, m, tolerance).score for g, m in zip(gv, mutual)]
                union = similarity_check(kq, kd, np.concatenate(gv), np.concatenate(mutual), tolerance).score
            assert [out["a"]["gv"][row, col], out["b"]["gv"][row, col]] == single, (row, col)
            assert out["union"]["union_gv"][row, col] == union, (row, col)
    assert (np.diag(out["union"]["union_gv"])[[1, 3]] > 20).all()  # the true pairs match well


@pytest.mark.parametrize("tolerance", [None, 0.027])
def test_the_block_pair_by_pair_with_lr_gives_the_batched_gv_and_union(tolerance):
    """With LR wanted the block scores pair by pair; GV and union GV are the batched pass's, and
    one descriptor alone is scored as it is beside the other."""
    pairs = [_two_descriptor_pair(s) for s in range(3)]
    sig = lambda kp, d, name: Signature(kp, d, None, name)  # noqa: E731
    queries = ([sig(p[0], p[2]["a"][0], "a") for p in pairs], [sig(p[0], p[2]["b"][0], "b") for p in pairs])
    database = ([sig(p[1], p[2]["a"][1], "a") for p in pairs], [sig(p[1], p[2]["b"][1], "b") for p in pairs])
    conf = EvalConf(gv_alpha=10, gv_rho=0.2, similarity_tolerance=tolerance, progress=False)
    skip = np.array([1, -1, 0])
    batched = score_block(queries, database, (("gv",), ("gv",)), conf, skip, progress=False, union=True)
    paired = score_block(queries, database, (("lr", "gv"), ("lr", "gv")), conf, skip, progress=False, union=True)
    for one, other in zip(batched, paired):
        for name, matrix in one.items():
            np.testing.assert_array_equal(matrix, other[name])
    alone, = score_block(queries[:1], database[:1], (("lr", "gv"),), conf, skip, progress=False)
    for name, matrix in alone.items():
        np.testing.assert_array_equal(matrix, paired[0][name])


def test_isotonic_calibrator_is_monotone_and_combinations_rank_the_same_way():
    scores = np.array([0, 1, 2, 3, 10, 40, 60, 80], float)
    same = np.array([0, 0, 0, 1, 0, 1, 1, 1], bool)
    calibrator = fit_calibrator(scores, same)
    p = calibrator.predict(np.array([0.0, 5.0, 50.0, 500.0]))
    assert (np.diff(p) >= 0).all() and p[0] == 0.0 and p[-1] == 1.0
    p_a, p_b = np.array([[0.1, 0.9, 0.5]]), np.array([[0.2, 0.8, 0.5]])
    for name in ("mean_probability", "sum_log_odds"):
        assert np.argsort(combine(p_a, p_b, name)[0]).tolist() == [0, 2, 1], name


@pytest.fixture(scope="module")
def tiny_aligned(synth_small, tmp_path_factory) -> Path:
    """synth_small aligned one tree a split, cut to PHOTOS_PER_SURFACE photos a surface."""
    aligned = align.main(align.AlignConf(split=(0.34, 0.33, 0.33), seed=0, progress=False), synth_small,
                         tmp_path_factory.mktemp("fusion") / "aligned")
    root = Path(aligned)
    tiny = tmp_path_factory.mktemp("fusion") / "tiny"
    splits = json.loads((root / "splits.json").read_text())
    for folder in sorted((root / "CropDataset").iterdir()):
        if folder.is_dir():
            photos = sorted(p for p in folder.iterdir() if p.suffix == ".jpg")[:PHOTOS_PER_SURFACE]
            (tiny / "CropDataset" / folder.name).mkdir(parents=True)
            for photo in photos:
                shutil.copy(photo, tiny / "CropDataset" / folder.name / photo.name)
                mask = photo.with_name(photo.stem + "_mask.png")
                if mask.is_file():
                    shutil.copy(mask, tiny / "CropDataset" / folder.name / mask.name)
    (tiny / "splits.json").write_text(json.dumps(splits))
    return tiny


def test_score_gap_places_the_threshold_above_every_impostor_and_counts_the_known():
    # 3 surfaces × 2 photos; scores: own surface 40 / 9 / 50 ..., other surfaces at most 12.
    surface = np.repeat(np.arange(3), 2)
    relevant = surface[:, None] == surface[None, :]
    scores = np.full((6, 6), 5.0)
    scores[relevant] = [0, 40, 40, 0, 0, 9, 9, 0, 0, 50, 50, 0]
    scores[0, 4] = 12.0
    np.fill_diagonal(scores, np.nan)
    gap = score_gap(scores, relevant)
    assert gap["queries"] == 6 and gap["impostor_best"]["max"] == 12.0 and gap["genuine_best"]["min"] == 9.0
    assert gap["threshold"] == 23.0  # ⌈√(13 · 40)⌉, the lowest genuine above the impostors being 40
    assert gap["known_rate"] == pytest.approx(4 / 6)  # the surface at 9 stays below


def test_fusion_rows_beside_each_descriptor_with_calibrators_fit_on_validation_only(tiny_aligned, tmp_path):
    out = tmp_path / "fused"
    argv = [str(tiny_aligned), "--descriptor", "sift,deepbark", "--fusion", "sift+deepbark", "--scoring", "gv",
            "--gv-alpha", "10", "--gv-rho", "0.2", "--train-split", "validation", "--out", str(out), "--quiet"]
    assert cli(argv) == 0
    report = json.loads((out / "report.json").read_text())
    rows = {(r["descriptor"], r["scoring"]): r["summary"] for r in report["main"]}
    assert set(rows) == {("sift", "gv"), ("deepbark", "gv"), ("sift+deepbark", "union_gv"),
                         ("sift+deepbark", "sum_gv"), ("sift+deepbark", "calibrated_gv")}
    dataset = load_dataset(tiny_aligned)
    calibration = report["fusion"]["calibration"]
    validation = dataset.split("validation")
    assert calibration["surface_ids"] == validation and not set(validation) & set(dataset.split("test"))
    n = PHOTOS_PER_SURFACE * len(validation)
    assert calibration["photos"] == n and calibration["pairs"] == n * (n - 1)
    assert calibration["same_surface_pairs"] == len(validation) * PHOTOS_PER_SURFACE * (PHOTOS_PER_SURFACE - 1)
    for summary in rows.values():
        assert summary["n_queries"] == PHOTOS_PER_SURFACE * len(dataset.split("test"))
        assert 0.0 <= summary["map"] <= 1.0
    assert set(report["fusion"]["combinations"]) == {"mean_probability", "sum_log_odds"}
    gaps = report["fusion"]["score_gaps"]
    assert set(gaps) == {"sift", "deepbark", "sum_gv", "union_gv"}
    assert gaps["sum_gv"]["queries"] == rows[("sift", "gv")]["n_queries"]
    assert gaps["sum_gv"]["impostor_best"]["max"] <= gaps["sift"]["impostor_best"]["max"] + \
        gaps["deepbark"]["impostor_best"]["max"]
    assert gaps["sum_gv"]["threshold"] > gaps["sum_gv"]["impostor_best"]["max"]
    markdown = (out / "report.md").read_text()
    assert "| SIFT+DeepBark | union GV |" in markdown and "| SIFT | GV |" in markdown
    assert (out / "figures" / "os_pr.png").is_file()
    # Each descriptor's own GV rows came from the fused pass's cache: a rerun scores nothing.
    assert cli(argv) == 0
    assert json.loads((out / "report.json").read_text())["timing"]["pairs"] == 0


def test_with_the_similarity_check_every_gv_row_counts_what_the_service_counts(tiny_aligned, tmp_path):
    plain, checked = tmp_path / "plain", tmp_path / "checked"
    argv = [str(tiny_aligned), "--descriptor", "sift,deepbark", "--fusion", "sift+deepbark", "--scoring", "gv",
            "--gv-alpha", "10", "--gv-rho", "0.2", "--train-split", "validation", "--quiet",
            "--cache", str(tmp_path / "cache")]
    assert cli(argv + ["--out", str(plain)]) == 0
    assert cli(argv + ["--out", str(checked), "--similarity-tolerance", "0.027"]) == 0
    before, after = (json.loads((out / "report.json").read_text()) for out in (plain, checked))
    assert after["conf"]["similarity_tolerance"] == 0.027 and before["conf"]["similarity_tolerance"] is None
    assert after["timing"]["pairs"] > 0  # other scores: not read from the plain run's cache
    rows = {(r["descriptor"], r["scoring"]): r["summary"] for r in after["main"]}
    assert {("sift", "gv"), ("sift+deepbark", "union_gv")} <= set(rows)
    gaps = after["fusion"]["score_gaps"]
    # the check keeps a subset of the mutual matches of both descriptors: a chance match scores little
    assert gaps["union_gv"]["impostor_best"]["max"] <= before["fusion"]["score_gaps"]["sum_gv"]["impostor_best"]["max"]
    assert gaps["union_gv"]["known_rate"] > 0


@pytest.mark.parametrize("fusion, descriptors, message", [
    ("sift+deepbark", "sift", "must also be in --descriptor"),
    ("sift+sift", "sift", "two different descriptors"),
    ("sift+deepbark+rootsift", "sift,deepbark,rootsift", "two different descriptors"),
])
def test_bad_fusion_values_are_refused_before_any_work(tiny_aligned, tmp_path, capsys, fusion, descriptors, message):
    with pytest.raises(ValueError, match=message):
        EvalConf(descriptors=tuple(descriptors.split(",")), scorings=("gv",), fusion=tuple(fusion.split("+")))
    out = tmp_path / "out"
    assert cli([str(tiny_aligned), "--descriptor", descriptors, "--fusion", fusion, "--scoring", "gv",
                "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_fusion_without_gv_or_with_distractors_or_an_unknown_name_is_refused(tiny_aligned, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="must include gv"):
        EvalConf(descriptors=("sift", "deepbark"), scorings=("lr",), fusion=("sift", "deepbark"))
    with pytest.raises(ValueError, match="without distractors"):
        EvalConf(descriptors=("sift", "deepbark"), scorings=("gv",), fusion=("sift", "deepbark"), distractors=5)
    with pytest.raises(ValueError, match="must not be the query split"):
        EvalConf(descriptors=("sift", "deepbark"), scorings=("gv",), fusion=("sift", "deepbark"),
                 calibration_split="test")
    with pytest.raises(SystemExit):
        cli([str(tiny_aligned), "--descriptor", "sift,deepbark", "--fusion", "sift+surf", "--out", str(out)])
    assert "--fusion" in capsys.readouterr().err
    assert not out.exists()
