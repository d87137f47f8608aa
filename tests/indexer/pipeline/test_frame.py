"""`barkid frame`: a print-ready sheet at exact scale whose phone photo `barkid align` aligns
with the same frame definition."""

from __future__ import annotations

import json
import re
import shutil
import struct
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from indexer.core.frame import PAGE_FRAME
from indexer.core.imageio import read_image, write_jpeg
from indexer.pipeline.align import cli as align_cli
from indexer.pipeline.align import main as align_main
from indexer.pipeline.align_conf import AlignConf
from indexer.pipeline.frame import PAPERS, FrameConf, cli, main
from indexer.pipeline.markers import ReferenceFrame, detect_markers
from indexer.synth.printed import photograph_sheet

PT_PER_CM = 72 / 2.54
DPI = 150  # the tests' sheets; the command's default is 300


@pytest.fixture(scope="module")
def printed(tmp_path_factory) -> SimpleNamespace:
    """The page frame on A4 and Letter, and three phone photos of the A4 sheet (window cut out,
    bark behind) with their true sheet -> photo homographies."""
    root = tmp_path_factory.mktemp("frame")
    out = main(FrameConf(papers=("a4", "letter"), dpi=DPI), None, root / "frame")
    record = json.loads((out / "frame-page.json").read_text())
    k = DPI / 2.54
    offset = np.array(record["sheets"]["a4"]["frame_top_left_cm"])
    sheet = read_image(out / "frame-page-a4.png")
    window = (PAGE_FRAME.window_corners_cm() + offset) * k - 0.5
    truth = {}
    folder = root / "photos" / "PG-tree-1_frame-1"
    folder.mkdir(parents=True)
    for seed in range(3):
        photo, H = photograph_sheet(sheet, k, window, seed=seed)
        write_jpeg(folder / f"phone_{seed}.jpg", photo, 92)
        truth[f"phone_{seed}"] = H
    return SimpleNamespace(out=out, record=record, k=k, offset=offset, sheet=sheet, photos=root / "photos",
                           folder=folder, truth=truth, root=root)


def test_the_sheets_are_at_exact_scale_in_every_format(printed):
    for paper in ("a4", "letter"):
        width_cm, height_cm = PAPERS[paper]
        pdf = (printed.out / f"frame-page-{paper}.pdf").read_bytes()
        box = [float(v) for v in re.search(rb"MediaBox \[ *([\d. ]+)\]", pdf).group(1).split()]
        assert box[2:] == pytest.approx([width_cm * PT_PER_CM, height_cm * PT_PER_CM], abs=0.01)
        svg = (printed.out / f"frame-page-{paper}.svg").read_text()
        size = re.search(r'width="([\d.]+)pt" height="([\d.]+)pt"', svg)
        assert [float(size.group(1)), float(size.group(2))] == pytest.approx(box[2:], abs=0.01)
        png = (printed.out / f"frame-page-{paper}.png").read_bytes()
        width, height = struct.unpack(">II", png[16:24])  # the IHDR chunk
        assert (width, height) == (int(width_cm / 2.54 * DPI), int(height_cm / 2.54 * DPI))  # whole pixels
        at = png.index(b"pHYs") + 4
        per_x, per_y, unit = struct.unpack(">IIB", png[at:at + 9])
        assert unit == 1 and [per_x * 0.0254, per_y * 0.0254] == pytest.approx([DPI, DPI], abs=0.05)  # per metre


def test_the_printed_markers_sit_where_the_definition_puts_them(printed):
    markers = detect_markers(cv2.cvtColor(printed.sheet, cv2.COLOR_BGR2GRAY))
    assert sorted(markers.centres) == [0, 1, 2, 3]
    expected = (PAGE_FRAME.marker_centres_cm() + printed.offset) * printed.k - 0.5
    found = np.array([markers.centres[i] for i in range(4)])
    np.testing.assert_allclose(found, expected, atol=1.0)  # the raster snaps the squares to whole pixels: 0.17 mm at 150 dpi
    corners = (PAGE_FRAME.marker_corners_cm() + printed.offset) * printed.k - 0.5
    np.testing.assert_allclose(np.array([markers.corners[i] for i in range(4)]), corners, atol=1.0)


def test_the_sheet_carries_its_ruler_dictionary_ids_and_build_instructions(printed):
    svg = (printed.out / "frame-page-a4.svg").read_text()
    for words in ("DICT_4X4_50", "must measure 10.0 cm", "Print at 100 %", "frame-page.json"):
        assert words in svg
    notes = (printed.out / "frame-page.md").read_text()
    assert "| 0 | top-left | 2 | 2 |" in notes and "| 2 | bottom-right | 23 | 14 |" in notes
    assert printed.record["frame"]["marker_cm"] == 3.0 and printed.record["frame"]["dictionary"] == "DICT_4X4_50"


def test_a_phone_photo_of_the_printed_page_aligns_with_the_frame_file(printed):
    out = align_main(AlignConf(frame=str(printed.out / "frame-page.json"), progress=False), printed.photos,
                     printed.root / "aligned")
    alignment = json.loads((out / "alignment.json").read_text())
    assert alignment["reference_frame"]["name"] == "page"
    frame = ReferenceFrame.from_spec(PAGE_FRAME, alignment["reference_frame"]["px_per_cm"])
    kr, k, (ox, oy) = frame.px_per_cm, printed.k, printed.offset
    r_to_sheet = np.array([[k / kr, 0, (0.5 / kr + ox) * k - 0.5], [0, k / kr, (0.5 / kr + oy) * k - 0.5], [0, 0, 1]])
    assert [p["status"] for p in alignment["photos"]] == ["ok"] * 3
    for photo in alignment["photos"]:
        true = printed.truth[Path(photo["file"]).stem] @ r_to_sheet
        corners = frame.bark_window.reshape(-1, 1, 2)
        error = np.linalg.norm(cv2.perspectiveTransform(corners, true) - cv2.perspectiveTransform(
            corners, np.array(photo["H_R_to_photo"])), axis=-1)
        assert error.max() < 1.5, (photo["file"], error.ravel())
        assert photo["reprojection_px"] < 2.5 and photo["checks"]["problems"] == []
    assert alignment["summary"]["surfaces_with_points"] == 1


def test_a_frame_too_large_for_the_paper_is_refused_before_anything_is_written(tmp_path, capsys):
    assert cli([str(tmp_path / "out"), "--frame", "thesis", "--paper", "a4"]) == 2
    err = capsys.readouterr().err
    assert "does not fit on a4" in err and "papers it fits: a1" in err
    assert not (tmp_path / "out").exists()
    assert cli([str(tmp_path / "out"), "--paper", "tabloid"]) == 2
    assert "unknown paper" in capsys.readouterr().err


def test_the_thesis_frame_prints_at_full_size_on_a1(tmp_path):
    assert cli([str(tmp_path), "--frame", "thesis", "--formats", "pdf,svg"]) == 0
    pdf = (tmp_path / "frame-thesis-a1.pdf").read_bytes()
    box = [float(v) for v in re.search(rb"MediaBox \[ *([\d. ]+)\]", pdf).group(1).split()]
    assert box[2:] == pytest.approx([84.1 * PT_PER_CM, 59.4 * PT_PER_CM], abs=0.01)
    record = json.loads((tmp_path / "frame-thesis.json").read_text())
    assert record["frame"]["size_cm"] == [67.5, 32.0] and record["sheets"]["a1"]["files"] == [
        "frame-thesis-a1.pdf", "frame-thesis-a1.svg"]
    assert "| 1 | top-right | 63.25 | 4.25 |" in (tmp_path / "frame-thesis.md").read_text()


def test_align_reads_the_frame_file_beside_the_photos_and_refuses_a_second_definition(printed, tmp_path):
    photos = tmp_path / "photos"
    (photos / "PG-tree-1_frame-1").mkdir(parents=True)
    for path in sorted(printed.folder.iterdir())[:2]:
        (photos / "PG-tree-1_frame-1" / path.name).symlink_to(path)
    (photos / "frame.json").write_text((printed.out / "frame-page.json").read_text())
    out = align_main(AlignConf(progress=False), photos, tmp_path / "aligned")
    alignment = json.loads((out / "alignment.json").read_text())
    assert alignment["reference_frame"]["name"] == "page" and alignment["summary"]["photos_ok"] == 2
    rendered = tmp_path / "rendered"  # a `barkid synth` folder: its manifest defines the frame
    shutil.copytree(photos, rendered, symlinks=True, ignore=shutil.ignore_patterns("frame.json"))
    (rendered / "manifest.json").write_text(json.dumps({"reference_frame": ReferenceFrame.default(20.0).to_json()}))
    with pytest.raises(ValueError, match="manifest.json defines the frame"):
        align_main(AlignConf(frame="page", progress=False), rendered, tmp_path / "synth-aligned")
    assert not (tmp_path / "synth-aligned").exists()


def test_align_refuses_an_unreadable_frame_file_before_writing(printed, tmp_path, capsys):
    (tmp_path / "bad.json").write_text('{"frame": {"format": "barkid-frame/1", "name": "x"}}')
    for frame in (tmp_path / "missing.json", tmp_path / "bad.json"):
        assert align_cli([str(printed.photos), str(tmp_path / "out"), "--frame", str(frame), "--quiet"]) == 2
        assert "frame definition" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
