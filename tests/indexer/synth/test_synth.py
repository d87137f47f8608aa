"""The synthetic Bark-Id generator: determinism, marker detection, the effect of light, bad input."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from indexer.core.imageio import read_image
from indexer.core.naming import FAMILIES, surface_family, tree_name
from indexer.synth import LIGHTS, SynthConf, cli, main
from indexer.synth.dataset import DEFAULT_FAMILIES
from indexer.synth.lights import RANDOM_LIGHT, RANDOM_POOL

SMALL = (400, 300)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def test_same_seed_gives_byte_identical_output_whatever_the_workers(tmp_path):
    conf = dict(trees=2, seed=3, distractors=2, size=SMALL, progress=False)
    one = main(SynthConf(**conf, workers=1), tmp_path / "one")
    two = main(SynthConf(**conf, workers=2), tmp_path / "two")
    files_one, files_two = _files(one), _files(two)
    assert len(files_one) == 1 + 4 * 12 + 2
    assert files_one.keys() == files_two.keys()
    assert all(files_one[name] == files_two[name] for name in files_one)


def test_different_seeds_give_different_surfaces(tmp_path):
    a = main(SynthConf(trees=1, seed=1, size=SMALL, progress=False), tmp_path / "a")
    b = main(SynthConf(trees=1, seed=2, size=SMALL, progress=False), tmp_path / "b")
    params_a = [s["params"] for s in _manifest(a)["surfaces"]]
    params_b = [s["params"] for s in _manifest(b)["surfaces"]]
    assert params_a != params_b
    # The two sides of one tree are distinct surfaces too.
    assert params_a[0] != params_a[1]
    name = "EL-tree-1_frame-1/EL-tree-1_frame-1_front_0.jpg"
    pixels_a, pixels_b = read_image(a / name), read_image(b / name)
    assert np.abs(pixels_a.astype(int) - pixels_b.astype(int)).mean() > 5


def test_manifest_follows_the_contract(synth_small):
    manifest = _manifest(synth_small)
    assert manifest["format"] == "barkid-synth/1" and manifest["seed"] == 7
    assert manifest["image_size"] == [1600, 1200]
    frame = manifest["reference_frame"]
    assert frame["marker_ids"] == [0, 1, 2, 3] and len(frame["marker_centres"]) == 4
    window = np.array(frame["bark_window"])
    k = frame["px_per_cm"]
    assert np.allclose(window[1, 0] - window[0, 0], 50.5 * k) and np.allclose(window[3, 1] - window[0, 1], 15 * k)
    assert len(manifest["surfaces"]) == 6 and len(manifest["distractors"]) == 6
    assert {s["family"] for s in manifest["surfaces"]} == {"elm", "redpine"}
    for surface in manifest["surfaces"]:
        assert surface["surface_id"].startswith(surface["tree_id"] + "_frame-")
        assert len(surface["images"]) == 12
        assert sorted((im["light"], im["pose"]) for im in surface["images"]) == sorted(
            (light, pose) for light in LIGHTS for pose in range(4))
        for image in surface["images"]:
            assert (synth_small / image["file"]).is_file()
            homography = np.array(image["H_R_to_image"])
            mapped = cv2.perspectiveTransform(np.array([frame["marker_centres"]], np.float64), homography)[0]
            assert np.allclose(mapped, image["marker_centres"], atol=1e-3)
    for distractor in manifest["distractors"]:
        photo = read_image(synth_small / distractor["file"])
        assert distractor["family"] in {"elm", "redpine"}
        assert 400 < photo.shape[1] < 1100 and 100 < photo.shape[0] < 400


def test_aruco_detector_finds_the_markers_where_the_manifest_says(synth_small, tmp_path):
    """≥ 99 % of 216 photos at 1600x1200 (the session's 72 and 144 more) with all four markers;
    detected centres (mean of the four corners, as in the thesis) within 1.5 px median."""
    more = main(SynthConf(trees=6, seed=101, size=(1600, 1200), workers=2, progress=False), tmp_path / "more")
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                       cv2.aruco.DetectorParameters())
    found, total, errors, failures = 0, 0, [], []
    for root in (synth_small, more):
        for surface in _manifest(root)["surfaces"]:
            for image in surface["images"]:
                total += 1
                corners, ids, _ = detector.detectMarkers(read_image(root / image["file"]))
                ids = [] if ids is None else ids.ravel().tolist()
                if sorted(ids) != [0, 1, 2, 3]:
                    failures.append((image["file"], ids))
                    continue
                found += 1
                for quad, marker_id in zip(corners, ids):
                    errors.append(np.linalg.norm(quad[0].mean(axis=0) - image["marker_centres"][marker_id]))
    rate, median = found / total, float(np.median(errors))
    print(f"all four markers found in {found}/{total} photos ({rate:.1%}); "
          f"median centre error {median:.3f} px, 95th percentile {np.quantile(errors, 0.95):.3f} px; failures {failures}")
    assert total >= 200
    assert rate >= 0.99
    assert median < 1.5


def _registered_bark(root: Path, image: dict, frame: dict) -> np.ndarray:
    """Warp a photo back into R and cut the bark window, 1 cm inset. -> (h, w) float32 grey."""
    photo = cv2.cvtColor(read_image(root / image["file"]), cv2.COLOR_BGR2GRAY)
    to_r = np.linalg.inv(np.array(image["H_R_to_image"]))
    registered = cv2.warpPerspective(photo, to_r, (frame["width"], frame["height"]), flags=cv2.INTER_AREA)
    window = np.array(frame["bark_window"])
    inset = frame["px_per_cm"]
    (x0, y0), (x1, y1) = window[0] + inset, window[2] - inset
    return registered[int(y0):int(y1), int(x0):int(x1)].astype(np.float32)


def _light_and_pose_differences(root: Path) -> tuple[float, float]:
    """Mean abs grey difference of registered bark between lights (same pose) and between
    poses (same light), over every surface of a synth folder."""
    manifest = _manifest(root)
    frame = manifest["reference_frame"]
    light_diffs, pose_diffs = [], []
    for surface in manifest["surfaces"]:
        by_key = {(im["light"], im["pose"]): im for im in surface["images"]}
        crops = {key: _registered_bark(root, im, frame) for key, im in by_key.items() if key[1] in (0, 1)}
        for pose in (0, 1):
            light_diffs.append(np.abs(crops[("front", pose)] - crops[("left", pose)]).mean())
            light_diffs.append(np.abs(crops[("left", pose)] - crops[("right", pose)]).mean())
        for light in LIGHTS:
            pose_diffs.append(np.abs(crops[(light, 0)] - crops[(light, 1)]).mean())
    return float(np.mean(light_diffs)), float(np.mean(pose_diffs))


def test_light_direction_changes_appearance_much_more_than_pose(synth_small):
    light_diff, pose_diff = _light_and_pose_differences(synth_small)
    print(f"mean abs grey difference on registered bark: between lights {light_diff:.2f}, "
          f"between poses under one light {pose_diff:.2f} (ratio {light_diff / pose_diff:.2f})")
    assert light_diff > 2.0 * pose_diff


def test_harsh_light_changes_the_same_bark_more_than_standard_light(tmp_path):
    """Same seed, same bark and camera poses; only the lamp placements differ."""
    differences = {}
    for light in ("standard", "harsh"):
        root = main(SynthConf(trees=1, seed=7, light=light, workers=2, progress=False), tmp_path / light)
        assert _manifest(root)["light"] == light
        differences[light] = _light_and_pose_differences(root)
    print({light: [round(v, 2) for v in d] for light, d in differences.items()})
    (standard_light, standard_pose), (harsh_light, harsh_pose) = differences["standard"], differences["harsh"]
    assert harsh_light > 1.3 * standard_light
    assert harsh_light / harsh_pose > standard_light / standard_pose


# sha256 of the photos (relative name + JPEG bytes, sorted) and of the per-photo manifest fields
# below, for trees=2, seed=11, distractors=1 at 400x300: the bytes standard and harsh light make,
# which the published figures and the tests' data come from (with this project's OpenCV and
# numpy; a version change that moves them needs the figures checked before other values are pinned).
UNCHANGED_LIGHTS = {
    "standard": ("bba9a86f96c90a43cee7c49ffbee6f5ae910bfad9068d26072ea975465eeafa1", "7495e633b46ab4d1"),
    "harsh": ("8d7491cf41e1902a314ecd3c9e4f1cca55835229eedf37dad29cb47181d4aebf", "21aaad40bd946759"),
}
PINNED_FIELDS = ("file", "light", "light_azimuth_deg", "light_elevation_deg", "pose", "H_R_to_image")


def _photo_digest(root: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.jpg")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


@pytest.mark.parametrize("light", sorted(UNCHANGED_LIGHTS))
def test_standard_and_harsh_light_render_the_same_bytes_for_a_seed(tmp_path, light):
    root = main(SynthConf(trees=2, seed=11, distractors=1, size=SMALL, light=light, progress=False), tmp_path / light)
    surfaces = _manifest(root)["surfaces"]
    fields = [[{key: image[key] for key in PINNED_FIELDS} for image in surface["images"]] for surface in surfaces]
    photos, manifest = UNCHANGED_LIGHTS[light]
    assert _photo_digest(root) == photos
    assert hashlib.sha256(json.dumps(fields).encode()).hexdigest()[:16] == manifest
    for surface in surfaces:  # one lamp per photo, recorded like random light's
        for image in surface["images"]:
            assert image["light_condition"] == light and not image["wet"] and image["ambient_fill"] == 0
            [lamp] = image["lamps"]
            assert lamp["kind"] == "tripod" and lamp["name"] == image["light"]
            assert lamp["azimuth_deg"] == image["light_azimuth_deg"]


def test_random_light_gives_every_photo_its_own_lamps_and_records_them(tmp_path):
    root = main(SynthConf(trees=2, seed=2, distractors=2, size=SMALL, light="random", preview=True, progress=False),
                tmp_path / "random")
    manifest = _manifest(root)
    assert manifest["light"] == "random"
    images = [image for surface in manifest["surfaces"] for image in surface["images"]]
    assert len(images) == 4 * 12
    r = RANDOM_LIGHT
    for image in images:
        assert (root / image["file"]).is_file() and image["light"] == "random"
        assert image["light_condition"] == "random"
        assert 1 <= len(image["lamps"]) <= 3
        assert r.ambient_fill[0] <= image["ambient_fill"] <= r.ambient_fill[1]
        for lamp in image["lamps"]:
            low, high = r.temperature_k if lamp["kind"] == "tripod" else r.flash_temperature_k
            assert low <= lamp["temperature_k"] <= high
            assert lamp["colour"][1] == pytest.approx(1.0)
            if lamp["kind"] == "tripod":
                assert r.above_plane_deg[0] - 1e-6 <= lamp["above_plane_deg"] <= r.above_plane_deg[1] + 1e-6
                assert lamp["beam"] == 0
            else:  # at the camera, which looks at the frame within 22° of square on
                assert lamp["above_plane_deg"] > 60 and lamp["beam"] >= r.flash_beam[0]
        if image["wet"]:
            assert image["wet_bark"]["specular_exponent"] >= r.wet_specular_exponent[0]
    lights = {json.dumps([(lamp["name"], lamp["power"]) for lamp in image["lamps"]]) for image in images}
    assert len(lights) == len(images)
    assert any(lamp["kind"] == "flash" for image in images for lamp in image["lamps"])
    assert any(image["wet"] for image in images) and not all(image["wet"] for image in images)
    for surface in manifest["surfaces"]:  # a surface's tripod lamps come from its pool of placements
        placements = {(lamp["name"], lamp["azimuth_deg"], lamp["elevation_deg"], lamp["distance_cm"])
                      for image in surface["images"] for lamp in image["lamps"] if lamp["kind"] == "tripod"}
        names = {placement[0] for placement in placements}
        assert len(placements) == len(names) and 3 <= len(names) <= RANDOM_POOL["random"]
    assert {d["light_condition"] for d in manifest["distractors"]} == {"random"}
    sheet = read_image(root / "preview.png")
    assert sheet.shape[1] == 4 * (400 + 4) and sheet.shape[0] > 3 * (300 + 4)


def test_mixed_light_gives_each_surface_standard_harsh_and_random_photos(tmp_path):
    root = main(SynthConf(trees=1, seed=3, distractors=3, size=SMALL, light="mixed", progress=False), tmp_path / "mixed")
    manifest = _manifest(root)
    for surface in manifest["surfaces"]:
        by_condition: dict[str, list[dict]] = {}
        for image in surface["images"]:
            by_condition.setdefault(image["light_condition"], []).append(image)
            assert image["light"] == image["light_condition"] and (root / image["file"]).is_file()
        assert {c: len(ims) for c, ims in by_condition.items()} == {"standard": 4, "harsh": 4, "random": 4}
        for condition in ("standard", "harsh"):  # one tripod placement of that set-up, four poses
            placements = {json.dumps(image["lamps"]) for image in by_condition[condition]}
            assert len(placements) == 1
            assert json.loads(placements.pop())[0]["name"] in LIGHTS
        assert sorted(image["pose"] for image in by_condition["random"]) == [0, 1, 2, 3]
    assert [d["light_condition"] for d in manifest["distractors"]] == ["standard", "harsh", "random"]


def test_random_light_photos_show_all_four_markers(tmp_path):
    """Grazing lamps, flash hot spots and wet glints at 1600x1200 still leave the markers readable."""
    root = main(SynthConf(trees=1, seed=31, light="random", size=(1600, 1200), workers=2, progress=False),
                tmp_path / "random")
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                       cv2.aruco.DetectorParameters())
    found = 0
    for surface in _manifest(root)["surfaces"]:
        for image in surface["images"]:
            _, ids, _ = detector.detectMarkers(read_image(root / image["file"]))
            found += ids is not None and sorted(ids.ravel().tolist()) == [0, 1, 2, 3]
    assert found >= 23  # of 24


def test_preview_writes_a_contact_sheet_of_one_surface(tmp_path):
    out = main(SynthConf(trees=1, seed=5, size=SMALL, preview=True, progress=False), tmp_path / "p")
    sheet = read_image(out / "preview.png")
    assert sheet.shape[1] == 4 * (400 + 4) and sheet.shape[0] > 3 * (300 + 4)


def test_every_family_renders_under_its_own_bark_id_code(tmp_path):
    """Each family of the naming module renders, its surfaces named by its code and read back as
    that family; the three synthetic-only families draw their own relief scale."""
    families = ("elm", "redpine", "lenticel", "birch", "blocky")
    assert set(FAMILIES) == set(families)
    root = main(SynthConf(trees=5, seed=4, families=families, size=SMALL, progress=False), tmp_path / "all")
    surfaces = _manifest(root)["surfaces"]
    assert sorted({s["family"] for s in surfaces}) == sorted(families)
    for surface in surfaces:
        assert surface_family(surface["surface_id"]) == surface["family"]
        assert surface["tree_id"] == tree_name(surface["family"], 1)
        assert ("relief_scale" in surface["params"]) == (surface["family"] not in DEFAULT_FAMILIES)
        photo = read_image(root / surface["images"][0]["file"])
        assert photo.shape == (SMALL[1], SMALL[0], 3) and photo.std() > 5


def test_default_families_are_elm_and_redpine(tmp_path, capsys):
    out = tmp_path / "default"
    assert cli([str(out), "--trees", "2", "--size", "400x300", "--quiet"]) == 0
    assert [s["family"] for s in _manifest(out)["surfaces"]] == ["elm", "elm", "redpine", "redpine"]
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["--trees", "0"], "--trees must be at least 1"),
    (["--trees", "1", "--families", "elm,oak"], "unknown bark family 'oak'"),
    (["--trees", "1", "--size", "12x"], "--size must look like"),
    (["--trees", "1", "--light", "disco"], "invalid choice: 'disco'"),
])
def test_bad_arguments_end_with_a_clear_message_and_write_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    assert _exit_code([str(out), *args, "--quiet"]) != 0
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_unwritable_or_occupied_out_is_refused_and_left_alone(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    assert cli([str(blocker / "dataset"), "--trees", "1", "--quiet"]) != 0
    assert "not a directory" in capsys.readouterr().err
    assert blocker.read_text() == "not a directory"
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "keep.txt").write_text("x")
    assert cli([str(occupied), "--trees", "1", "--quiet"]) != 0
    assert "not empty" in capsys.readouterr().err
    assert [p.name for p in occupied.iterdir()] == ["keep.txt"]


def _exit_code(argv: list[str]) -> int:
    """cli's return code, or argparse's exit code for arguments it rejects itself."""
    try:
        return cli(argv)
    except SystemExit as error:
        return int(error.code or 0)
