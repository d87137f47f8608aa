"""`barkid train --jitter appearance`: shading, shot noise and JPEG on top of the standard jitter,
which stays as it was."""

import json

import cv2
import numpy as np
import torch

from models.augment import APPEARANCE, STANDARD, Jitter, augment_patches, jitter_for, jpeg_quantise
from models.train import cli

TINY = ["--arch", "squeezebark", "--batch", "8", "--threads", "1"]


def _bark_like(count: int, seed: int = 0) -> torch.Tensor:
    """Smooth textures with edges, like bark patches: (count, 1, 64, 64) float 0–255."""
    rng = np.random.default_rng(seed)
    noise = rng.random((count, 64, 64)).astype(np.float32) * 255
    return torch.from_numpy(np.stack([cv2.GaussianBlur(p, (0, 0), 1.5) for p in noise])[:, None])


def test_the_standard_profile_draws_the_same_numbers_as_before_the_appearance_options():
    x = _bark_like(6)
    before = augment_patches(x, torch.Generator().manual_seed(3), Jitter())
    now = augment_patches(x, torch.Generator().manual_seed(3), STANDARD)
    assert torch.equal(before, now)
    assert jitter_for({}, "standard") == jitter_for({})


def test_jpeg_quantisation_loses_what_opencvs_jpeg_loses_at_each_quality():
    x = _bark_like(1, seed=1).round()
    photo = x[0, 0].numpy().astype(np.uint8)
    for quality in (90, 50, 20):
        ours = jpeg_quantise(x, torch.tensor([float(quality)]), (0, 0))[0, 0].numpy()
        ok, data = cv2.imencode(".jpg", photo, [cv2.IMWRITE_JPEG_QUALITY, quality])
        theirs = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE).astype(np.float32)
        error_ours, error_theirs = np.abs(ours - photo).mean(), np.abs(theirs - photo).mean()
        assert ok and 0.7 * error_theirs < error_ours < 1.3 * error_theirs, (quality, error_ours, error_theirs)


def test_appearance_jitter_changes_patches_more_and_keeps_range_and_reproducibility():
    x = _bark_like(64)
    standard = augment_patches(x, torch.Generator().manual_seed(5), jitter_for({}, "standard"))
    appearance = augment_patches(x, torch.Generator().manual_seed(5), jitter_for({}, "appearance"))
    again = augment_patches(x, torch.Generator().manual_seed(5), jitter_for({}, "appearance"))
    assert torch.equal(appearance, again) and appearance.shape == x.shape
    assert float(appearance.min()) >= 0 and float(appearance.max()) <= 255
    assert float((appearance - x).abs().mean()) > 1.2 * float((standard - x).abs().mean())


def test_shading_puts_a_brightness_gradient_across_a_flat_patch():
    flat = torch.full((16, 1, 64, 64), 128.0)
    only_shading = Jitter(rotation_deg=0, half_turn_probability=0, zoom=0, blur_probability=0, gamma=1.0,
                          contrast=(1.0, 1.0), brightness=0.0, noise_sigma=0.0, shading=APPEARANCE.shading)
    shaded = augment_patches(flat, torch.Generator().manual_seed(0), only_shading)
    spread = (shaded.amax(dim=(1, 2, 3)) - shaded.amin(dim=(1, 2, 3)))
    assert float(spread.max()) > 40 and float(shaded.mean()) == float(shaded.mean().clamp(120, 136))


def test_a_run_records_its_jitter_profile_and_resume_refuses_another(bark_aligned, tmp_path, capsys):
    run = tmp_path / "run"
    assert cli([str(bark_aligned), str(run), *TINY, "--steps", "2", "--val-every", "1", "--jitter", "appearance"]) == 0
    assert json.loads((run / "log.json").read_text())["conf"]["jitter"] == "appearance"
    assert cli([str(bark_aligned), str(run), *TINY, "--steps", "3", "--val-every", "1", "--resume"]) == 2
    assert "jitter='standard' (saved 'appearance')" in capsys.readouterr().err
    assert cli([str(bark_aligned), str(run), *TINY, "--steps", "3", "--val-every", "1", "--resume",
                "--jitter", "appearance"]) == 0


def test_a_run_saved_before_jitter_profiles_resumes_as_standard(bark_aligned, tmp_path):
    run = tmp_path / "run"
    assert cli([str(bark_aligned), str(run), *TINY, "--steps", "1", "--val-every", "1"]) == 0
    last = torch.load(run / "last.pt", weights_only=False)
    del last["conf"]["jitter"]
    torch.save(last, run / "last.pt")
    assert cli([str(bark_aligned), str(run), *TINY, "--steps", "2", "--val-every", "1", "--resume"]) == 0
