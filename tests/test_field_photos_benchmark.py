"""`benchmarks/field_photos.py`'s extra enrolled rows: a copy of an enrolled photo is detected by
the service at the asked multiple of the photo's own detection scale, or not sent at all."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.field_photos import scaled_copy
from benchmarks.field_photos_levers import chart, lever_rows, table
from indexer.core.imageio import decode_image, encode_jpeg
from indexer.core.keypoints import working_factor
from indexer.core.signatures import SIGNATURE_PRESETS

CONF = SIGNATURE_PRESETS["sift"]


def detected_width(width: int, height: int) -> float:
    return width / working_factor(width, height, CONF.phi, CONF.max_side)


@pytest.mark.parametrize("factor", [0.5, 2.0])
def test_a_scaled_copy_is_detected_at_the_factor_times_the_photo_scale(factor):
    photo = encode_jpeg(np.random.default_rng(0).integers(0, 255, (225, 758, 3), dtype=np.uint8), 92)
    copy = decode_image(scaled_copy(photo, factor))
    ratio = detected_width(copy.shape[1], copy.shape[0]) / detected_width(758, 225)
    assert ratio == pytest.approx(factor, rel=0.01)


def test_a_finer_copy_the_working_size_would_bring_back_down_is_not_made():
    phone = encode_jpeg(np.zeros((720, 2424, 3), np.uint8), 92)  # detected at the 1,600 px working size
    assert scaled_copy(phone, 2.0) is None and scaled_copy(phone, 0.5) is not None


def _row(condition: str, strength: float, tree: str | None, outcome: str, wall_s: float) -> dict:
    return {"files": [f"{condition}.jpg"], "tree": tree, "condition": condition, "strength": strength,
            "outcome": outcome, "wall_s": wall_s}


def test_the_levers_table_counts_each_levers_right_and_novel_answers_and_charts_them(tmp_path):
    runs = {
        "served": [_row("yaw", 35.0, "T1", "right", 0.2), _row("yaw", 35.0, "T2", "novel", 0.2),
                   _row("yaw", 35.0, None, "novel", 0.3)],
        "tilts": [_row("yaw", 35.0, "T1", "right", 0.2), _row("yaw", 35.0, "T2", "right", 0.2),
                  _row("yaw", 35.0, None, "novel", 0.8)],
    }
    paths = []
    for lever, rows in runs.items():
        path = tmp_path / f"result-{lever}.json"
        pair = {**rows[0], "files": ["a.jpg", "b.jpg"], "outcome": "wrong"}  # pairs are not single photos
        path.write_text(json.dumps({"runs": [{"lever": lever, "tag": lever, "rows": rows + [pair]}]}))
        paths.append(path)
    levers = lever_rows(paths)
    assert [lever["lever"] for lever in levers] == ["served", "tilts"]
    assert levers[0]["cells"] == {("yaw", 35.0): [1, 2]} and levers[1]["cells"] == {("yaw", 35.0): [2, 2]}
    assert levers[1]["novel"] == (1, 1) and levers[1]["novel_ms"] / levers[1]["known_ms"] == pytest.approx(4.0)
    text = table(levers)
    assert "| yaw 35° | 0.500 (1/2) | 1.000 (2/2) |" in text and "| 1.50 | 4.00 |" in text
    out = chart(levers, tmp_path / "levers.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
