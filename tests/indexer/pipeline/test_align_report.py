"""`barkid align`'s contact sheet: every photo with its markers, crop and reprojection error, and
for each failure the reason and what to retake — on phone photos of a printed page frame spoiled
the ways real ones are (glare on a marker, a marker out of view, blur, too far away)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from indexer.core.frame import PAGE_FRAME
from indexer.core.imageio import write_jpeg
from indexer.pipeline.align import cli
from indexer.pipeline.align_report import RETAKE
from indexer.pipeline.frame import FrameConf
from indexer.pipeline.frame import main as frame_main
from indexer.synth.printed import photograph_sheet
from tests.indexer.pipeline.conftest import marker_quad

DPI = 150


@pytest.fixture(scope="module")
def sheet_run(tmp_path_factory) -> SimpleNamespace:
    """One `barkid align` run over a good photo of the printed page frame and its spoiled copies."""
    root = tmp_path_factory.mktemp("contact")
    frame_dir = frame_main(FrameConf(papers=("a4",), formats=("png",), dpi=DPI), None, root / "frame")
    offset = np.array(json.loads((frame_dir / "frame-page.json").read_text())["sheets"]["a4"]["frame_top_left_cm"])
    k = DPI / 2.54
    sheet = cv2.imread(str(frame_dir / "frame-page-a4.png"))
    good, _ = photograph_sheet(sheet, k, (PAGE_FRAME.window_corners_cm() + offset) * k - 0.5, seed=7)
    grey = cv2.cvtColor(good, cv2.COLOR_BGR2GRAY)
    centre_1 = marker_quad(grey, 1).mean(0)
    glare = good.copy()
    cv2.circle(glare, tuple(int(v) for v in centre_1), int(np.ptp(marker_quad(grey, 1)[:, 0])), (255, 255, 255), -1)
    left_of_3 = int(min(marker_quad(grey, i)[:, 0].min() for i in (1, 2))) - 5
    photos = {"good": good, "glare": glare, "cut": good[:, :left_of_3],
              "blurred": cv2.GaussianBlur(good, (0, 0), 3.0),
              "far": cv2.resize(good, None, fx=0.12, fy=0.12, interpolation=cv2.INTER_AREA)}
    folder = root / "in" / "PG-tree-1_frame-1"
    folder.mkdir(parents=True)
    for name, image in photos.items():
        write_jpeg(folder / f"{name}.jpg", image, 92)
    (folder / "broken.jpg").write_bytes(b"not a jpeg")
    assert cli([str(root / "in"), str(root / "out"), "--frame", str(frame_dir / "frame-page.json"), "--quiet"]) == 0
    alignment = json.loads((root / "out" / "alignment.json").read_text())
    by_stem = {p["file"].split("/")[-1].split(".")[0]: p for p in alignment["photos"]}
    return SimpleNamespace(out=root / "out", photos=by_stem, html=(root / "out" / "contact_sheet.html").read_text())


def _kinds(entry: dict) -> list[str]:
    return [p["kind"] for p in entry["checks"]["problems"]]


def test_a_good_photo_passes_with_a_small_reprojection_error(sheet_run):
    good = sheet_run.photos["good"]
    assert good["status"] == "ok" and _kinds(good) == []
    assert good["checks"]["reprojection_px"] < 2.5 and good["checks"]["marker_side_px"] > 60


def test_glare_over_a_marker_is_named_as_the_cause_of_the_missing_marker(sheet_run):
    glare = sheet_run.photos["glare"]
    assert glare["status"] == "failed" and _kinds(glare) == ["glare", "markers-missing"]
    assert "marker(s) 1 washed out" in glare["checks"]["problems"][0]["detail"]


def test_markers_cut_off_by_the_photo_edge_are_named_out_of_view(sheet_run):
    cut = sheet_run.photos["cut"]
    assert cut["status"] == "failed" and _kinds(cut)[0] == "out-of-view" and _kinds(cut)[-1] == "markers-missing"


def test_blur_and_distance_are_flagged_with_what_to_retake(sheet_run):
    assert "blur" in _kinds(sheet_run.photos["blurred"])
    assert "scale" in _kinds(sheet_run.photos["far"])
    for entry in sheet_run.photos.values():
        for problem in entry["checks"]["problems"]:
            assert problem["retake"] == RETAKE[problem["kind"]]


def test_an_unreadable_file_is_listed_as_unreadable(sheet_run):
    assert sheet_run.photos["broken"]["status"] == "error" and _kinds(sheet_run.photos["broken"]) == ["unreadable"]


def test_the_contact_sheet_shows_failures_first_with_thumbnails_and_retake_advice(sheet_run):
    html = sheet_run.html
    cards = [html.index(f"PG-tree-1_frame-1/{n}.jpg —") for n in ("broken", "cut", "glare", "blurred", "far", "good")]
    assert max(cards[:3]) < min(cards[3:5]) and max(cards[3:5]) < cards[5]  # failed, then to check, then ok
    assert RETAKE["glare"] in html and "reprojection px" in html
    for entry in sheet_run.photos.values():
        for name in (entry.get("thumbnails") or {}).values():
            assert (sheet_run.out / "contact" / "PG-tree-1_frame-1" / name).stat().st_size > 1000
    assert set(sheet_run.photos["good"]["thumbnails"]) == {"photo", "crop"}
    assert set(sheet_run.photos["glare"]["thumbnails"]) == {"photo"}
