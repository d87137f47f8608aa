"""The held-out generator (`barkid synth --generator cellular`): it renders the Bark-Id layout
that `barkid align` reads, the same bytes for a seed, bark unlike the default generator's, and
its forests are refused to vocabularies and calibration."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from indexer.core.imageio import read_image
from indexer.pipeline.align import main as align
from indexer.pipeline.align_conf import AlignConf
from indexer.pipeline.calibrate import cli as calibrate_cli
from indexer.pipeline.index import cli as index_cli
from indexer.synth import SynthConf, cellular, cli, main
from indexer.synth.cellular import GENERATOR_VERSION, LIGHT_SLOTS, bayer_sensor, disc_optics, spectral_noise, worley
from indexer.synth.scene import sensor

SMALL = (400, 300)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


@pytest.fixture(scope="module")
def cellular_forest(tmp_path_factory) -> Path:
    return main(SynthConf(trees=1, seed=5, size=(1600, 1200), generator="cellular", progress=False),
                tmp_path_factory.mktemp("cellular") / "forest")


def test_a_cellular_forest_aligns_with_barkid_align_unchanged(cellular_forest, tmp_path):
    aligned = align(AlignConf(split=(0.5, 0.0, 0.5), progress=False), cellular_forest, tmp_path / "aligned")
    alignment = json.loads((aligned / "alignment.json").read_text())
    assert alignment["summary"]["photos_ok"] == 24 and alignment["summary"]["photos_failed"] == 0
    assert min(alignment["summary"]["points_per_surface"].values()) > 20
    assert alignment["source"] == {"generator": "cellular", "held_out": True}
    patches = np.load(aligned / "BarkAligned" / "CW-tree-1_frame-1.npy")
    assert patches.shape[1:] == (12, 64, 64)


def test_the_manifest_records_the_generator_its_version_and_its_lights(cellular_forest):
    manifest = _manifest(cellular_forest)
    assert manifest["generator"] == "cellular" and manifest["held_out"] is True and manifest["light"] == "cellular"
    for surface in manifest["surfaces"]:
        assert surface["family"] == "cellular" and surface["surface_id"].startswith("CW-tree-1_frame-")
        assert surface["generator_version"] == GENERATOR_VERSION == "cellular/2"
        assert sorted({image["light"] for image in surface["images"]}) == sorted(LIGHT_SLOTS)
        assert len(surface["images"]) == 12
        for image in surface["images"]:
            assert image["light_condition"] == f"cellular-{image['light']}" and len(image["lamps"]) == 1
            assert (cellular_forest / image["file"]).is_file()


def test_each_light_slot_is_a_low_sun_from_its_own_direction_with_its_own_exposure(cellular_forest):
    """The lights are grazing suns 10–30° above the frame plane, a weak sky, and the three slots of
    a surface differ in the sun's direction and in the exposure's factor."""
    for surface in _manifest(cellular_forest)["surfaces"]:
        slots = {image["light"]: image for image in surface["images"]}
        for image in slots.values():
            assert 10.0 - 0.01 <= image["lamps"][0]["above_plane_deg"] <= 30.0 + 0.01
            assert 0.02 <= image["sky"]["fill"] <= 0.1 and 0.5 - 1e-3 <= image["sky"]["gain"] <= 2.0 + 1e-3
        lamps = [image["lamps"][0] for image in slots.values()]
        assert len({(lamp["azimuth_deg"], lamp["elevation_deg"]) for lamp in lamps}) == 3
        assert len({image["sky"]["gain"] for image in slots.values()}) == 3


def test_same_seed_gives_the_same_bytes_whatever_the_workers_and_another_seed_other_bark(tmp_path):
    conf = dict(trees=1, size=SMALL, generator="cellular", progress=False)
    one = _files(main(SynthConf(**conf, seed=3, workers=1), tmp_path / "one"))
    two = _files(main(SynthConf(**conf, seed=3, workers=2), tmp_path / "two"))
    other = main(SynthConf(**conf, seed=4), tmp_path / "other")
    assert len(one) == 1 + 2 * 12 and one == two
    name = sorted(n for n in one if n.endswith("_graze1_0.jpg"))[0]
    photo = read_image(tmp_path / "one" / name).astype(int)
    assert np.abs(photo - read_image(other / name).astype(int)).mean() > 5


def test_the_default_generator_is_unchanged_and_differs_from_the_cellular_one(tmp_path):
    default = main(SynthConf(trees=1, seed=3, size=SMALL, progress=False), tmp_path / "default")
    cellular = main(SynthConf(trees=1, seed=3, size=SMALL, generator="cellular", progress=False), tmp_path / "cellular")
    a, b = _manifest(default), _manifest(cellular)
    assert a["generator"] == "families" and a["held_out"] is False and a["light"] == "standard"
    assert set(a["surfaces"][0]["params"]).isdisjoint({"metric_exponent", "cell_length_cm"})
    assert {"metric_exponent", "cell_length_cm", "roughness"} <= set(b["surfaces"][0]["params"])
    assert {image["light"] for image in a["surfaces"][0]["images"]} == {"front", "left", "right"}


def _unguarded_disc_optics(radiance, ratio, scale, rng):
    """`disc_optics` as it was before small photos were handled: the disc normalised by its sum
    whatever it is (NaN when no supersample falls inside)."""
    radius_photo = float(rng.uniform(0.5, 1.6)) * max(scale, 0.3)
    out = cv2.GaussianBlur(radiance, (0, 0), max(0.5 * math.sqrt(max(ratio * ratio - 1.0, 0.0)), 0.3))
    radius = radius_photo * ratio
    half = int(math.ceil(radius)) + 1
    sub = (np.arange(-half, half + 1, 0.25) + 0.125)[:, None]
    inside = (sub ** 2 + sub.T ** 2 <= radius * radius).astype(np.float32)
    size = 2 * half + 1
    kernel = inside[:4 * size, :4 * size].reshape(size, 4, size, 4).mean(axis=(1, 3))
    return cv2.filter2D(out, -1, kernel / kernel.sum()), {"defocus_disc_px": round(radius_photo, 3)}


def test_a_small_cellular_render_warns_nothing_and_its_camera_gives_finite_pixels(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning (NaN in the disc, a NaN cast) fails the render
        forest = main(SynthConf(trees=1, seed=3, size=SMALL, generator="cellular", progress=False), tmp_path / "small")
        radiance = np.random.default_rng(0).uniform(0.0, 1.0, (64, 64, 3)).astype(np.float32)
        # A disc narrower than its supersampling (a small photo's): only the low-pass is left.
        optics, _ = disc_optics(radiance, 0.1, 0.3, np.random.default_rng(1))
        photo = bayer_sensor(optics, 1.0, np.random.default_rng(2))
    assert np.isfinite(optics).all()
    assert np.array_equal(optics, cv2.GaussianBlur(radiance, (0, 0), 0.3))
    assert photo.dtype == np.uint8 and photo.std() > 0
    photos = sorted(forest.rglob("*.jpg"))
    assert len(photos) == 2 * 12 and all(read_image(p).std() > 1 for p in photos)


def test_full_size_cellular_renders_are_byte_identical_to_the_unguarded_disc(cellular_forest, tmp_path, monkeypatch):
    monkeypatch.setattr(cellular, "disc_optics", _unguarded_disc_optics)  # the code path before the guard
    before = main(SynthConf(trees=1, seed=5, size=(1600, 1200), generator="cellular", progress=False),
                  tmp_path / "before")
    assert _files(before) == _files(cellular_forest)


def test_worley_cracks_lie_where_two_cells_meet():
    rng = np.random.default_rng(0)
    f1, f2, cells = worley(rng, (120, 200), 30.0, 20.0, 2.0, 0.0)
    assert (f2 >= f1).all() and f1.max() < 1.5
    border = np.zeros(cells.shape, bool)
    border[:, 1:] |= cells[:, 1:] != cells[:, :-1]
    assert np.median((f2 - f1)[border]) < 0.1 < np.median((f2 - f1)[~border])
    grain = spectral_noise(rng, (64, 64), 8.0, 8.0)
    assert abs(float(grain.mean())) < 1e-3 and abs(float(grain.std()) - 1) < 1e-3


def test_the_bayer_sensors_noise_is_spread_over_neighbours_and_channels_by_demosaicing():
    """One noisy raw value per pixel, interpolated into three colours: the noise of neighbouring
    pixels and of the channels of one pixel is correlated, unlike the default sensor's."""
    grey = np.full((128, 128, 3), 0.1, np.float32)
    correlation = {}
    for name, camera in (("bayer", bayer_sensor), ("default", sensor)):
        photo = camera(grey, 1.0, np.random.default_rng(2)).astype(float)[8:-8, 8:-8]
        green, red = photo[..., 1] - photo[..., 1].mean(), photo[..., 2] - photo[..., 2].mean()
        correlation[name] = (float((green[:, 1:] * green[:, :-1]).mean() / green.var()),
                             float((green * red).mean() / np.sqrt(green.var() * red.var())))
    assert correlation["bayer"][0] > 0.5 and correlation["bayer"][0] > 2 * correlation["default"][0], correlation
    assert correlation["bayer"][1] > 0.5 and correlation["bayer"][1] > 2 * correlation["default"][1], correlation


@pytest.mark.parametrize("args, message", [
    (["--light", "harsh"], "draws its own lights"),
    (["--distractors", "2"], "renders no distractors"),
])
def test_options_of_the_default_generator_are_refused_and_write_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    assert cli([str(out), "--trees", "1", "--generator", "cellular", *args, "--quiet"]) == 2
    assert message in capsys.readouterr().err and not out.exists()


def test_a_vocabulary_or_a_calibration_on_the_held_out_forest_is_refused(cellular_forest, tmp_path, capsys):
    data_dir = tmp_path / "service"
    photo = sorted(cellular_forest.rglob("*.jpg"))[0]
    with pytest.raises(SystemExit) as error:
        index_cli(["vocab", str(cellular_forest), "--data-dir", str(data_dir)])
    assert error.value.code == 2 and "held-out generator 'cellular'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        calibrate_cli(["--positives", str(photo), "--negatives", str(photo.parent), "--data-dir", str(data_dir)])
    assert error.value.code == 2 and "--allow-held-out" in capsys.readouterr().err
    assert not data_dir.exists()
