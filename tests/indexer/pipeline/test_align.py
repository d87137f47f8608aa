"""`barkid align`: markers -> homographies -> crops and Bark-Aligned tuples, on synthetic photos
whose true poses are known from the manifest (which the alignment itself never reads)."""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from indexer.core.imageio import read_image, read_mask
from indexer.core.patches import apply_homography
from indexer.core.signatures import NORMALISE
from indexer.pipeline.align import SurfacePhotos, _align_surface, align_photo, cli, main
from indexer.pipeline.align_conf import AlignConf
from indexer.pipeline.markers import ReferenceFrame, detect_markers
from tests.indexer.pipeline.conftest import manifest_of, over_marker

COVERED_ID = 2


def _link_surface(src: Path, dst: Path) -> None:
    dst.mkdir(parents=True)
    for path in sorted(src.iterdir()):
        os.symlink(path, dst / path.name)


def _true_homography(frame: dict, image: dict) -> np.ndarray:
    """R -> photo from the manifest at full precision: the manifest's marker centres are the exact
    projections of R's marker centres (its H_R_to_image is rounded to 6 decimals, which moves
    points by up to ~1.4 px at the far side of R)."""
    H, _ = cv2.findHomography(np.asarray(frame["marker_centres"], np.float64),
                              np.asarray(image["marker_centres"], np.float64), 0)
    return H


@pytest.fixture(scope="module")
def aligned(synth_small: Path, tmp_path_factory) -> SimpleNamespace:
    """One alignment run over 2 trees (4 surfaces) of synth_small; one surface holds a photo
    with a marker painted over, a truncated JPEG and a text file."""
    manifest = manifest_of(synth_small)
    by_tree: dict[str, list[str]] = {}
    for s in manifest["surfaces"]:
        by_tree.setdefault(s["tree_id"], []).append(s["surface_id"])
    trees = [next(t for t in sorted(by_tree) if t.startswith(p)) for p in ("EL", "RP")]
    surface_ids = sorted(sid for t in trees for sid in by_tree[t])
    defective = by_tree[trees[1]][0]
    root = tmp_path_factory.mktemp("align")
    inputs = root / "in"
    inputs.mkdir()
    shutil.copy(synth_small / "manifest.json", inputs / "manifest.json")
    os.symlink(synth_small / "distractors", inputs / "distractors")
    for sid in surface_ids:
        _link_surface(synth_small / sid, inputs / sid)
    photos = sorted((inputs / defective).glob("*.jpg"))
    covered = photos[0]
    image = read_image(covered)
    covered.unlink()
    cv2.imwrite(str(covered), over_marker(image, COVERED_ID, 1.3, lambda v: 128.0))
    truncated = inputs / defective / f"{defective}_zz_truncated.jpg"
    truncated.write_bytes(photos[1].read_bytes()[:20000])
    text = inputs / defective / "notes.txt"
    text.write_text("not a photo\n")
    out = main(AlignConf(progress=False), inputs, root / "out")
    return SimpleNamespace(
        inputs=inputs, out=out, manifest=manifest, surface_ids=surface_ids, defective=defective,
        intact=[s for s in surface_ids if s != defective], covered=covered, truncated=truncated,
        text=text, alignment=json.loads((out / "alignment.json").read_text()),
    )


def test_patch_centres_of_a_point_map_to_the_same_point_of_R_under_the_true_poses(aligned):
    frame = aligned.manifest["reference_frame"]
    images = {im["file"]: im for s in aligned.manifest["surfaces"] for im in s["images"]}
    worst = []
    for entry in aligned.alignment["photos"]:
        if entry["surface_id"] not in aligned.intact:
            continue
        assert entry["status"] == "ok", entry["reason"]
        points = np.load(aligned.out / "BarkAligned" / "points" / f"{entry['surface_id']}.npy")[:, :2]
        centres = apply_homography(points, np.asarray(entry["H_R_to_crop"])).astype(np.float64)
        in_photo = centres + entry["crop_box"][:2]  # downsize 1: the crop is a plain window
        truth = _true_homography(frame, images[entry["file"]])
        back = apply_homography(in_photo, np.linalg.inv(truth)).astype(np.float64)
        worst.append(float(np.abs(back - points).max()))
        # The manifest's own (rounded) H_R_to_image is the same pose, to its rounding.
        rounded = apply_homography(points, np.asarray(images[entry["file"]]["H_R_to_image"]))
        assert np.abs(rounded - apply_homography(points, truth)).max() < 3.0
    print(f"patch centres vs truth, R px: median of per-photo max {np.median(worst):.2f}, worst {max(worst):.2f}")
    assert len(worst) == 12 * len(aligned.intact)
    assert max(worst) < 1.5


def test_the_patches_of_a_point_show_the_same_bark(aligned):
    patches = np.load(aligned.out / "BarkAligned" / f"{aligned.intact[0]}.npy").astype(np.float32)
    centre = patches[:, :, 16:48, 16:48].reshape(len(patches), 12, -1)
    centre = (centre - centre.mean(-1, keepdims=True)) / (centre.std(-1, keepdims=True) + 1e-6)
    same = np.einsum("npd,nqd->npq", centre, centre) / centre.shape[-1]  # (n, 12, 12) correlations
    off_diagonal = ~np.eye(12, dtype=bool)
    same_point = float(same[:, off_diagonal].mean())
    other = np.roll(centre, 1, axis=0)  # each point against the next point
    other_point = float((np.einsum("npd,nqd->npq", centre, other) / centre.shape[-1])[:, off_diagonal].mean())
    print(f"mean correlation of patch centres: same point {same_point:.3f}, other point {other_point:.3f}")
    assert same_point > other_point + 0.25


def test_output_has_the_published_format(aligned):
    out = aligned.out
    written = sorted(p.stem for p in (out / "BarkAligned").glob("*.npy"))
    assert written == aligned.surface_ids  # one file per surface folder, named like it
    for sid in aligned.surface_ids:
        patches = np.load(out / "BarkAligned" / f"{sid}.npy")
        points = np.load(out / "BarkAligned" / "points" / f"{sid}.npy")
        k = 11 if sid == aligned.defective else 12
        assert patches.dtype == np.uint8 and patches.ndim == 4 and patches.shape[1:] == (k, 64, 64)
        assert len(patches) > 20
        assert points.dtype == np.float32 and points.shape == (len(patches), 4)
        info = aligned.alignment["surfaces"][sid]
        assert info["n_points"] == len(patches)
        photos = sorted(p.stem for p in (aligned.inputs / sid).glob("*.jpg")
                        if p not in (aligned.covered, aligned.truncated, aligned.text))
        assert info["photos"] == photos  # patch order = sorted file names
        for stem in photos:
            crop = read_image(out / "CropDataset" / sid / f"{stem}.jpg")
            mask = read_mask(out / "CropDataset" / sid / f"{stem}_mask.png")
            assert mask.shape == crop.shape[:2] and set(np.unique(mask)) == {0, 255}
            far_outside = cv2.dilate(mask, np.ones((9, 9), np.uint8)) == 0
            assert crop[far_outside].max() < 12  # painted one colour (black), up to JPEG ringing
    for entry in aligned.alignment["photos"]:
        if entry["status"] == "ok":
            assert np.asarray(entry["H_R_to_crop"]).shape == (3, 3) and entry["reason"] is None
    for d in aligned.manifest["distractors"]:
        name = Path(d["file"]).name
        copied = out / "CropDataset" / "distractors" / name
        assert copied.read_bytes() == (aligned.inputs / d["file"]).read_bytes()
        mask = read_mask(copied.with_name(f"{copied.stem}_mask.png"))
        assert mask.shape == read_image(copied).shape[:2] and mask.min() == 255
    assert (out / "aligned_example.png").stat().st_size > 10_000


def test_a_covered_marker_is_retried_then_reported_by_name_with_the_reason(aligned):
    result = detect_markers(cv2.cvtColor(read_image(aligned.covered), cv2.COLOR_BGR2GRAY))
    assert result.missing == [COVERED_ID]
    assert result.tries == ["plain", "subtract-65", "subtract-100", "clahe", "normalize", "equalize", "sharpen-blend"]
    name = f"{aligned.defective}/{aligned.covered.name}"
    entry = next(p for p in aligned.alignment["photos"] if p["file"] == name)
    assert entry["status"] == "failed"
    assert name in entry["reason"] and f"marker(s) {COVERED_ID} not found" in entry["reason"]
    assert "subtract-65, subtract-100" in entry["reason"]
    assert entry["reason"] in aligned.alignment["summary"]["failures"]
    assert not (aligned.out / "CropDataset" / aligned.defective / f"{aligned.covered.stem}.jpg").exists()


def test_unreadable_files_are_reported_by_name_and_the_rest_is_processed(aligned):
    entries = {p["file"]: p for p in aligned.alignment["photos"]}
    truncated = entries[f"{aligned.defective}/{aligned.truncated.name}"]
    text = entries[f"{aligned.defective}/{aligned.text.name}"]
    assert truncated["status"] == "error" and aligned.truncated.name in truncated["reason"]
    assert "truncated" in truncated["reason"]
    assert text["status"] == "error" and aligned.text.name in text["reason"] and "not an image" in text["reason"]
    summary = aligned.alignment["summary"]
    assert summary["photos"] == 12 * len(aligned.surface_ids) + 2
    assert summary["photos_ok"] == 12 * len(aligned.surface_ids) - 1
    assert summary["surfaces_with_points"] == len(aligned.surface_ids)


def test_splits_keep_trees_whole_and_list_families(aligned):
    splits = json.loads((aligned.out / "splits.json").read_text())
    listed = splits["train"] + splits["validation"] + splits["test"]
    assert sorted(listed) == aligned.surface_ids
    tree_of = {s["surface_id"]: s["tree_id"] for s in aligned.manifest["surfaces"]}
    for name in ("train", "validation", "test"):
        others = [s for other in ("train", "validation", "test") if other != name for s in splits[other]]
        assert not {tree_of[s] for s in splits[name]} & {tree_of[s] for s in others}
    assert splits["by_family"] == {
        "elm": [s for s in aligned.surface_ids if s.startswith("EL")],
        "redpine": [s for s in aligned.surface_ids if s.startswith("RP")],
    }


def test_splits_json_is_written_after_every_other_output_so_a_reader_waiting_on_it_finds_the_run_whole(aligned):
    written = {p.name: p.stat().st_mtime_ns for p in aligned.out.iterdir() if p.is_file()}
    assert {"alignment.json", "contact_sheet.html", "splits.json"} <= set(written)
    assert max(written, key=lambda name: (written[name], name == "splits.json")) == "splits.json", written
    assert not list(aligned.out.glob(".*.tmp"))  # written durably, no temporary file left


def test_the_manifest_records_how_the_patches_were_cut(aligned):
    conf = json.loads((aligned.out / "alignment.json").read_text())["conf"]
    assert conf["patch_mode"] == "oriented" and conf["orientation"] == "keypoint"
    assert conf["detect_sigma"] == 3.0  # the learned descriptors' query-time blur
    assert conf["detect_contrast"] == 0.04  # OpenCV's default unless asked
    assert conf["detect_normalise"] == NORMALISE  # as the presets detect, unless asked


def test_downsize_rescales_the_crop_and_its_homography(synth_small):
    manifest = manifest_of(synth_small)
    frame = ReferenceFrame.from_manifest(manifest["reference_frame"])
    quad = frame.inset_quad(frame.margin_for(None))
    image = read_image(synth_small / manifest["surfaces"][0]["images"][0]["file"])
    full = align_photo(image, frame, quad, AlignConf())
    half = align_photo(image, frame, quad, AlignConf(downsize=2.0))
    assert abs(half.crop.shape[1] - full.crop.shape[1] / 2) <= 1 and abs(half.crop.shape[0] - full.crop.shape[0] / 2) <= 1
    points = quad.mean(0) + np.array([[0, 0], [200, 50], [-300, -60]], np.float64)
    in_full = apply_homography(points, full.H_R_to_crop).astype(np.float64)
    in_half = apply_homography(points, half.H_R_to_crop).astype(np.float64)
    scale = np.array([half.crop.shape[1] / full.crop.shape[1], half.crop.shape[0] / full.crop.shape[0]])
    assert np.allclose(scale, 0.5, atol=0.002)
    assert np.abs((in_full + 0.5) * scale - 0.5 - in_half).max() < 0.01  # pixel centres, as cv2.resize
    assert abs(half.mask.mean() * 1.0 - full.mask.mean()) < 3.0
    assert half.crop_px_per_cm == pytest.approx(full.crop_px_per_cm / 2, rel=0.01)


def test_cli_without_manifest_reports_failures_and_prints_a_summary(synth_small, tmp_path, capsys, caplog):
    surface = manifest_of(synth_small)["surfaces"][0]
    sid = surface["surface_id"]
    folder = tmp_path / "in" / sid
    folder.mkdir(parents=True)
    for im in surface["images"][:3]:
        os.symlink(synth_small / im["file"], folder / Path(im["file"]).name)
    covered = folder / Path(surface["images"][3]["file"]).name
    cv2.imwrite(str(covered), over_marker(read_image(synth_small / surface["images"][3]["file"]), 1, 1.3,
                                          lambda v: 128.0))
    with caplog.at_level(logging.WARNING, logger="indexer.pipeline.align"):
        rc = cli([str(tmp_path / "in"), str(tmp_path / "out"), "--quiet", "--downsize", "1.5"])
    printed = capsys.readouterr().out
    assert rc == 0
    assert "aligned 3/4 photos (1 failed)" in printed
    assert f"{sid}/{covered.name}: marker(s) 1 not found" in printed
    assert covered.name in caplog.text
    alignment = json.loads((tmp_path / "out" / "alignment.json").read_text())
    assert alignment["reference_frame"]["px_per_cm"] == pytest.approx(36.0 / 1.5)  # the default frame
    assert np.load(tmp_path / "out" / "BarkAligned" / f"{sid}.npy").shape[1:] == (3, 64, 64)
    splits = json.loads((tmp_path / "out" / "splits.json").read_text())
    assert splits["by_family"] == {"elm" if sid.startswith("EL") else "redpine": [sid]}


def test_cli_rejects_bad_arguments_and_writes_nothing(tmp_path, capsys):
    assert cli([str(tmp_path / "missing"), str(tmp_path / "out")]) == 2
    assert "not a folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli([str(tmp_path / "empty"), str(tmp_path / "out")]) == 2
    assert "no surface folders" in capsys.readouterr().err
    for bad in (["--split", "0.5,0.5,0.5"], ["--downsize", "0.5"], ["--patch-mode", "square"], ["--margin", "-1"]):
        with pytest.raises(SystemExit) as exit_info:
            cli([str(tmp_path / "empty"), str(tmp_path / "out"), *bad])
        assert exit_info.value.code == 2
    assert cli([str(tmp_path / "empty"), str(tmp_path / "out"), "--detect-normalise", "clahe:0:8"]) == 2
    assert "clahe" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_parallel_workers_write_the_same_files(synth_small, tmp_path):
    manifest = manifest_of(synth_small)
    for surface in manifest["surfaces"][:2]:
        folder = tmp_path / "in" / surface["surface_id"]
        folder.mkdir(parents=True)
        for im in surface["images"][:2]:
            os.symlink(synth_small / im["file"], folder / Path(im["file"]).name)
    one = main(AlignConf(progress=False), tmp_path / "in", tmp_path / "one")
    two = main(AlignConf(progress=False, workers=2), tmp_path / "in", tmp_path / "two")
    files = sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file() and p.suffix in (".npy", ".jpg", ".png"))
    # patches + points, crops + masks, contact-sheet thumbnails (photo + crop), example
    assert len(files) == 2 * (1 + 1) + 2 * 2 * 2 + 2 * 2 * 2 + 1
    for rel in files:
        if rel.name != "aligned_example.png":
            assert (one / rel).read_bytes() == (two / rel).read_bytes(), rel


def test_a_frame_whose_ids_go_the_other_way_round_is_recognised_per_surface(synth_small):
    manifest = manifest_of(synth_small)
    frame = ReferenceFrame.from_manifest(manifest["reference_frame"])
    # The same frame with its ids read mirrored (0<->1, 2<->3): what a real frame built the
    # other way round looks like against the default layout.
    mirrored = ReferenceFrame(frame.width, frame.height, frame.px_per_cm, frame.marker_centres[[1, 0, 3, 2]],
                              frame.bark_window)
    quad = mirrored.inset_quad(mirrored.margin_for(None))
    s = manifest["surfaces"][0]
    surface = SurfacePhotos(s["surface_id"], s["tree_id"], s["family"], synth_small / s["surface_id"],
                      [synth_small / im["file"] for im in s["images"][:3]])
    entries, photos = _align_surface(surface, mirrored, quad, AlignConf(), strict_chirality=False)
    assert [e["status"] for e in entries] == ["ok"] * 3 and all(p.mirrored for p in photos)
    entries, photos = _align_surface(surface, mirrored, quad, AlignConf(), strict_chirality=True)
    assert [e["status"] for e in entries] == ["failed"] * 3 and photos == [None] * 3
    assert "go round the other way" in entries[0]["reason"] and Path(s["images"][0]["file"]).name in entries[0]["reason"]
