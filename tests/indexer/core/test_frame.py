"""The frame's one definition: what `barkid synth` renders, `barkid frame` prints and `barkid
align` reads."""

from __future__ import annotations

import json

import numpy as np
import pytest

from indexer.core.frame import FRAMES, PAGE_FRAME, THESIS_FRAME, FrameSpec, load_frame, marker_bits
from indexer.synth.scene import BORDER_CM, FABRIC_CM, MARKER_CM, WINDOW_CM, Layout


def test_the_synthetic_renderer_draws_the_thesis_frame_of_the_definition():
    assert (WINDOW_CM, BORDER_CM, MARKER_CM, FABRIC_CM) == ((50.5, 15.0), 8.5, 6.0, 7.2)
    assert THESIS_FRAME.size_cm == (67.5, 32.0)
    np.testing.assert_array_equal(Layout(20.0).marker_centres_cm(), THESIS_FRAME.marker_centres_cm())


def test_a_frame_definition_round_trips_through_its_json(tmp_path):
    for spec in FRAMES.values():
        path = tmp_path / f"frame-{spec.name}.json"
        path.write_text(json.dumps({"frame": spec.to_json(), "sheets": {}}))
        assert load_frame(path) == spec
        assert load_frame(spec.name) == spec


def test_marker_corners_are_the_squares_around_the_centres_in_arucos_order():
    corners = PAGE_FRAME.marker_corners_cm()
    assert corners.shape == (4, 4, 2)
    np.testing.assert_allclose(corners.mean(1), PAGE_FRAME.marker_centres_cm())
    np.testing.assert_allclose(corners[0, 1] - corners[0, 0], [PAGE_FRAME.marker_cm, 0])
    np.testing.assert_allclose(corners[0, 3] - corners[0, 0], [0, PAGE_FRAME.marker_cm])


def test_marker_patterns_are_six_cells_with_a_black_border():
    bits = marker_bits(2)
    assert bits.shape == (6, 6)
    assert bits[0].all() and bits[-1].all() and bits[:, 0].all() and bits[:, -1].all()
    assert not np.array_equal(marker_bits(0), marker_bits(1))


@pytest.mark.parametrize("change, message", [
    ({"dictionary": "DICT_6X6_250"}, "DICT_4X4_50"),
    ({"marker_ids": (4, 5, 6, 7)}, "ids 0..3"),
    ({"quiet_cm": 2.0}, "marker_cm < quiet_cm"),
    ({"border_cm": float("nan")}, "number of cm"),
])
def test_a_frame_detection_cannot_read_is_refused(change, message):
    fields = {"name": "x", "window_cm": (10.0, 5.0), "border_cm": 4.0, "marker_cm": 3.0, "quiet_cm": 3.6, **change}
    with pytest.raises(ValueError, match=message):
        FrameSpec(**fields)


def test_a_file_that_is_not_a_frame_definition_is_refused_by_name(tmp_path):
    (tmp_path / "x.json").write_text('{"format": "something-else"}')
    with pytest.raises(ValueError, match="not a frame definition"):
        load_frame(tmp_path / "x.json")
    with pytest.raises(ValueError, match="cannot read"):
        load_frame(tmp_path / "missing.json")
