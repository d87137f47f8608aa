"""`barkid train` on a tiny random Bark-Aligned folder: outputs, exact resume, sampling, bad input."""

import json
import shutil

import numpy as np
import torch

from models.augment import augment_patches, jitter_for
from models.data import BarkAlignedPoints, PairSampler, data_patches, fixed_validation_pairs
from models.train import cli

from .conftest import SURFACES, write_bark_aligned

TINY = ["--arch", "squeezebark", "--batch", "8", "--threads", "1"]


def _train(data, out, *extra):
    return cli([str(data), str(out), *TINY, *extra])


def test_three_steps_write_checkpoints_log_and_curve_and_resume_continues_the_count(bark_aligned, tmp_path):
    run = tmp_path / "run"
    assert _train(bark_aligned, run, "--steps", "3", "--val-every", "2") == 0
    for name in ("best.pt", "last.pt", "log.json", "curve.png"):
        assert (run / name).is_file(), name
    assert (run / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    log = json.loads((run / "log.json").read_text())
    assert log["status"] == "step-budget" and log["step"] == 3
    assert [h["step"] for h in log["history"]] == [2, 3]  # every 2 steps and at the budget
    assert all(0.0 <= h["val_p1"] <= 1.0 and h["train_loss"] > 0 for h in log["history"])
    assert log["data"]["train_surfaces"] == 3 and log["data"]["validation_surfaces"] == 2
    best = torch.load(run / "best.pt", weights_only=False)
    assert best["arch"] == "squeezebark" and best["step"] == log["best"]["step"]

    assert _train(bark_aligned, run, "--steps", "5", "--val-every", "2", "--resume") == 0
    log = json.loads((run / "log.json").read_text())
    assert log["step"] == 5 and [h["step"] for h in log["history"]] == [2, 3, 4, 5]
    assert torch.load(run / "last.pt", weights_only=False)["step"] == 5


def test_resume_continues_exactly_as_an_uninterrupted_run(bark_aligned, tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    assert _train(bark_aligned, straight, "--steps", "4", "--val-every", "2") == 0
    assert _train(bark_aligned, resumed, "--steps", "2", "--val-every", "2") == 0
    assert _train(bark_aligned, resumed, "--steps", "4", "--val-every", "2", "--resume") == 0
    a = torch.load(straight / "last.pt", weights_only=False)
    b = torch.load(resumed / "last.pt", weights_only=False)
    assert a["step"] == b["step"] == 4
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    losses = lambda run: [h["train_loss"] for h in json.loads((run / "log.json").read_text())["history"]]
    assert losses(straight) == losses(resumed)


def test_bad_input_gives_an_error_and_writes_nothing(bark_aligned, tmp_path, capsys):
    no_splits = tmp_path / "no_splits"
    shutil.copytree(bark_aligned / "BarkAligned", no_splits / "BarkAligned")
    assert _train(no_splits, tmp_path / "out1", "--steps", "1") == 2
    assert "splits.json" in capsys.readouterr().err
    assert not (tmp_path / "out1").exists()

    leaked = SURFACES["validation"][0]
    assert _train(bark_aligned, tmp_path / "out2", "--steps", "1", "--train-surfaces", leaked) == 2
    assert "validation/test" in capsys.readouterr().err and not (tmp_path / "out2").exists()

    assert _train(bark_aligned, tmp_path / "out3", "--steps", "1", "--batch", "1000") == 2
    assert "training points" in capsys.readouterr().err and not (tmp_path / "out3").exists()

    assert _train(bark_aligned, tmp_path / "out4", "--steps", "1", "--resume") == 2
    assert "last.pt" in capsys.readouterr().err


def test_existing_run_is_not_overwritten_and_resume_refuses_changed_options(bark_aligned, tmp_path, capsys):
    run = tmp_path / "run"
    assert _train(bark_aligned, run, "--steps", "1") == 0
    before = (run / "last.pt").read_bytes()
    assert _train(bark_aligned, run, "--steps", "1") == 2
    assert "--resume" in capsys.readouterr().err
    assert cli([str(bark_aligned), str(run), "--arch", "squeezebark", "--batch", "16", "--steps", "2", "--resume"]) == 2
    assert "batch=16" in capsys.readouterr().err
    assert (run / "last.pt").read_bytes() == before


def test_family_filter_keeps_one_family(bark_aligned, tmp_path):
    run = tmp_path / "elm"
    assert _train(bark_aligned, run, "--steps", "1", "--family", "elm") == 0
    data = json.loads((run / "log.json").read_text())["data"]
    assert data["train_surface_ids"] == ["EL-tree-1_frame-1", "EL-tree-2_frame-1"]
    assert data["validation_surfaces"] == 1


def test_sampler_draws_distinct_points_each_with_two_different_photos(bark_aligned):
    points = BarkAlignedPoints(bark_aligned, SURFACES["train"])
    sampler = PairSampler(points.patches_per_point, batch=8, seed=3)
    seen = []
    for _ in range(len(points) // 8):  # one epoch
        ids, photos = sampler.next()
        assert len(set(ids.tolist())) == 8
        assert np.all(photos[:, 0] != photos[:, 1]) and photos.min() >= 0 and photos.max() < 12
        seen.extend(ids.tolist())
    # 36 points, batch 8: one epoch is 4 batches of 32 distinct points; the tail of 4 is skipped.
    assert len(seen) == len(set(seen)) == 32
    sampler.next()
    assert sampler.epoch == 1 and sampler.cursor == 8
    pairs = points.gather(ids, photos)
    assert pairs.shape == (8, 2, 64, 64) and pairs.dtype == np.uint8


def test_validation_pairs_are_fixed_by_the_seed(bark_aligned):
    points = BarkAlignedPoints(bark_aligned, SURFACES["validation"])
    a, b = fixed_validation_pairs(points, 0, None), fixed_validation_pairs(points, 0, None)
    assert a.shape == (len(points), 2, 64, 64) and np.array_equal(a, b)
    assert not np.array_equal(a, fixed_validation_pairs(points, 1, None))
    assert fixed_validation_pairs(points, 0, 5).shape == (5, 2, 64, 64)


def test_jitter_keeps_range_and_shape_and_is_reproducible():
    x = torch.rand(6, 1, 64, 64) * 255
    a = augment_patches(x, torch.Generator().manual_seed(5))
    b = augment_patches(x, torch.Generator().manual_seed(5))
    assert a.shape == x.shape and torch.equal(a, b)
    assert float(a.min()) >= 0 and float(a.max()) <= 255
    assert float((a - x).abs().mean()) > 1.0


def test_the_data_patch_settings_travel_with_the_checkpoint_and_set_the_jitter(bark_aligned, tmp_path):
    # no manifest (hand-made arrays): the current defaults
    assert data_patches(bark_aligned)["orientation"] == "keypoint"
    unrecorded = tmp_path / "manifest_without_orientation"
    shutil.copytree(bark_aligned, unrecorded)
    (unrecorded / "alignment.json").write_text(json.dumps({"conf": {"patch_mode": "oriented"}}))
    assert data_patches(unrecorded) == {"mode": "oriented", "orientation": "structure", "detect_sigma": 0.0,
                                        "detect_contrast": 0.04, "detect_normalise": "none"}
    assert jitter_for(data_patches(unrecorded)).half_turn_probability == 0.5  # an axis has no direction
    assert jitter_for(data_patches(bark_aligned)).half_turn_probability == 0.0
    run = tmp_path / "run"
    assert _train(unrecorded, run, "--steps", "1", "--val-every", "1") == 0
    best = torch.load(run / "best.pt", weights_only=False)
    assert best["data"]["patches"]["orientation"] == "structure"


def test_init_starts_from_another_runs_weights(bark_aligned, tmp_path, capsys):
    first, second = tmp_path / "first", tmp_path / "second"
    assert _train(bark_aligned, first, "--steps", "2", "--val-every", "2") == 0
    # lr 0: the weights cannot move, so the second run's are exactly those it started from
    assert _train(bark_aligned, second, "--steps", "1", "--val-every", "1", "--lr", "0",
                  "--init", str(first / "best.pt")) == 0
    a = torch.load(first / "best.pt", weights_only=False)["model"]
    b = torch.load(second / "last.pt", weights_only=False)
    assert b["conf"]["init"] == str(first / "best.pt")
    for key, value in a.items():
        if value.is_floating_point() and "running" not in key:
            assert torch.equal(value, b["model"][key]), key
    assert cli([str(bark_aligned), str(tmp_path / "third"), "--arch", "deepbark", "--batch", "8",
                "--threads", "1", "--steps", "1", "--init", str(first / "best.pt")]) == 2
    assert "--init" in capsys.readouterr().err
    assert not (tmp_path / "third").exists()


def test_several_data_folders_train_on_all_their_surfaces_and_resume(bark_aligned, tmp_path, capsys):
    other = write_bark_aligned(tmp_path / "other", seed=1)  # the same surface ids, other patches
    run = tmp_path / "run"
    assert cli([str(bark_aligned), str(other), str(run), *TINY, "--steps", "2", "--val-every", "2"]) == 0
    data = json.loads((run / "log.json").read_text())["data"]
    assert data["data_folders"] == [str(bark_aligned.resolve()), str(other.resolve())]
    assert data["train_surfaces"] == 6 and data["validation_surfaces"] == 4
    assert data["train_surface_ids"] == SURFACES["train"] * 2
    assert data["train_surface_folders"] == [0, 0, 0, 1, 1, 1]
    assert data["train_points"] == 6 * 12 and data["validation_points"] == 4 * 12

    assert cli([str(bark_aligned), str(other), str(run), *TINY, "--steps", "3", "--val-every", "2", "--resume"]) == 0
    assert json.loads((run / "log.json").read_text())["step"] == 3
    # the same folders in another order are another run: its sampler state would not fit
    assert cli([str(other), str(bark_aligned), str(run), *TINY, "--steps", "4", "--resume"]) == 2
    assert "DATA folders" in capsys.readouterr().err
    assert torch.load(run / "last.pt", weights_only=False)["step"] == 3


def test_several_data_folders_keep_one_family_where_they_have_it(bark_aligned, tmp_path):
    elm_only = write_bark_aligned(tmp_path / "elm_only", seed=2)
    splits = json.loads((elm_only / "splits.json").read_text())
    del splits["by_family"]["redpine"]
    (elm_only / "splits.json").write_text(json.dumps(splits))
    run = tmp_path / "redpine"
    assert cli([str(bark_aligned), str(elm_only), str(run), *TINY, "--steps", "1", "--family", "redpine"]) == 0
    data = json.loads((run / "log.json").read_text())["data"]
    assert data["train_surface_ids"] == ["RP-tree-1_frame-1"] and data["train_surface_folders"] == [0]


def test_several_data_folders_refuse_mixed_patch_settings_and_surface_lists(bark_aligned, tmp_path, capsys):
    thesis = write_bark_aligned(tmp_path / "thesis", seed=3)
    (thesis / "alignment.json").write_text(json.dumps({"conf": {"patch_mode": "thesis", "orientation": "keypoint"}}))
    assert cli([str(bark_aligned), str(thesis), str(tmp_path / "out1"), *TINY, "--steps", "1"]) == 2
    assert "cut their patches differently" in capsys.readouterr().err
    assert cli([str(bark_aligned), str(thesis), str(tmp_path / "out2"), *TINY, "--steps", "1",
                "--train-surfaces", SURFACES["train"][0]]) == 2
    assert "single DATA" in capsys.readouterr().err
    assert cli([str(bark_aligned), str(bark_aligned), str(tmp_path / "out3"), *TINY, "--steps", "1"]) == 2
    assert "given twice" in capsys.readouterr().err
    assert not any((tmp_path / name).exists() for name in ("out1", "out2", "out3"))
