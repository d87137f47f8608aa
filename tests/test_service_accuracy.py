"""The pure parts of `benchmarks/service_accuracy.py`: which photos of a synth manifest are front-lit
(enrolled) and side-lit (queried), and how identify answers are counted."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from benchmarks.service_accuracy import (
    NOVEL_OUTCOMES,
    TEST_OUTCOMES,
    outcome_of,
    percentiles_ms,
    placement,
    spread,
    surfaces_of,
    table_rows,
    tally,
    tilt_homography,
)


def photo(surface: str, light: str, pose: int, *, with_light_field: bool = True) -> dict:
    entry = {"file": f"{surface}/{surface}_{light}_{pose}.jpg", "pose": pose,
             "lamps": [{"kind": "tripod", "name": light, "azimuth_deg": {"front": 0, "left": -65, "right": 65}[light]}]}
    if with_light_field:
        entry["light"] = light
    return entry


def manifest(*surfaces: str) -> dict:
    return {"surfaces": [{"surface_id": s, "tree_id": s.split("_frame")[0],
                          "images": [photo(s, light, pose) for light in ("right", "front", "left") for pose in range(4)]}
                         for s in surfaces]}


def answer(novel: bool = False, ambiguous: bool = False, *trees: str) -> dict:
    return {"novel": novel, "ambiguous": ambiguous,
            "candidates": [{"external_ref": t, "score": 50 - i} for i, t in enumerate(trees)]}


def test_front_lit_photos_are_enrolled_and_the_left_and_right_ones_queried():
    surfaces = surfaces_of(manifest("EL-tree-1_frame-1", "EL-tree-1_frame-2"))
    one = surfaces["EL-tree-1_frame-2"]
    assert one.tree_id == "EL-tree-1"
    assert one.front == tuple(f"EL-tree-1_frame-2_front_{i}.jpg" for i in range(4))
    assert len(one.side) == 8 and all("_left_" in n or "_right_" in n for n in one.side)
    assert not set(one.front) & set(one.side)


def test_placement_falls_back_to_the_one_tripod_lamp_when_the_light_field_is_missing():
    assert placement(photo("EL-tree-1_frame-1", "left", 2, with_light_field=False)) == "left"
    with pytest.raises(ValueError, match="one tripod"):
        placement({"file": "x.jpg", "lamps": [{"kind": "flash", "name": "flash"}]})


def test_a_manifest_under_random_light_is_refused():
    broken = manifest("EL-tree-1_frame-1")
    broken["surfaces"][0]["images"][0]["light"] = "random"
    with pytest.raises(ValueError, match="neither front nor side"):
        surfaces_of(broken)


def test_only_an_unambiguous_answer_naming_the_tree_first_counts_as_right():
    assert outcome_of(answer(False, False, "EL-tree-1", "EL-tree-2"), "EL-tree-1") == "right"
    assert outcome_of(answer(False, False, "EL-tree-2", "EL-tree-1"), "EL-tree-1") == "wrong"
    assert outcome_of(answer(False, True, "EL-tree-1", "EL-tree-2"), "EL-tree-1") == "ambiguous"
    assert outcome_of(answer(True, False, "EL-tree-1"), "EL-tree-1") == "novel"
    assert outcome_of(answer(True, False), "EL-tree-1") == "novel"


def test_a_never_enrolled_photo_is_novel_named_or_ambiguous():
    assert outcome_of(answer(True, False, "EL-tree-3"), None) == "novel"
    assert outcome_of(answer(False, False, "EL-tree-3"), None) == "named"
    assert outcome_of(answer(False, True, "EL-tree-3", "EL-tree-4"), None) == "ambiguous"


def test_tally_gives_every_outcome_a_count_and_a_rate_and_refuses_unknown_ones():
    counted = tally(["right", "right", "novel", "wrong"], TEST_OUTCOMES)
    assert counted["count"] == {"right": 2, "wrong": 1, "novel": 1, "ambiguous": 0}
    assert counted["rate"]["right"] == 0.5 and counted["rate"]["ambiguous"] == 0.0
    assert math.isnan(tally([], NOVEL_OUTCOMES)["rate"]["novel"])
    with pytest.raises(ValueError, match="named"):
        tally(["named"], TEST_OUTCOMES)


def test_spread_keeps_both_ends_of_the_sorted_list_and_all_without_a_limit():
    items = [f"EL-tree-{i}" for i in range(10)] + [f"RP-tree-{i}" for i in range(10)]
    picked = spread(items, 4)
    assert len(picked) == 4 and picked[0] == "EL-tree-0" and picked[-1] == "RP-tree-9"
    assert spread(items, None) == sorted(items) and spread(items, 50) == sorted(items)


def test_percentiles_are_in_milliseconds():
    times = percentiles_ms([0.1, 0.2, 0.3, 0.4, 1.0])
    assert times["p50"] == pytest.approx(300.0) and times["max"] == pytest.approx(1000.0)
    assert times["p95"] == pytest.approx(880.0)


def test_table_row_gives_the_rates_and_the_right_rate_per_bark_family(tmp_path):
    tests = [{"photo": "EL-tree-1_frame-1_left_0.jpg", "outcome": "right", "right_first": True},
             {"photo": "EL-tree-1_frame-1_left_1.jpg", "outcome": "novel", "right_first": True},
             {"photo": "RP-tree-2_frame-1_right_0.jpg", "outcome": "right", "right_first": True},
             {"photo": "RP-tree-2_frame-1_right_1.jpg", "outcome": "wrong", "right_first": False}]
    result = {"forest": "harsh", "descriptor": "sift",
              "test": tally([q["outcome"] for q in tests], TEST_OUTCOMES) | {"queries": 4, "ambiguous_right_first": 0},
              "never_enrolled": tally(["novel", "named"], NOVEL_OUTCOMES) | {"queries": 2},
              "wall_ms": {"p50": 500.0, "p95": 900.0}, "calibration": {"threshold": 17.0, "min_margin": 8.0},
              "queries": {"test": tests}}
    path = tmp_path / "result.json"
    path.write_text(json.dumps(result))
    (row,) = table_rows([path])
    assert "**0.500** (2/4)" in row and "**0.500** (1/2)" in row
    assert "EL 0.500, RP 0.500" in row and "| 0.750 |" in row and "17 / 8" in row and "500 / 900" in row


def test_no_tilt_is_the_photo_itself():
    h, size = tilt_homography(600, 400, 0.0)
    np.testing.assert_allclose(h, np.eye(3), atol=1e-9)
    assert size == (600, 400)


@pytest.mark.parametrize("degrees", [15.0, -30.0, 45.0])
def test_a_tilted_view_shows_only_bark_of_the_photo_and_keeps_verticals_vertical(degrees):
    h, (w, hh) = tilt_homography(600, 400, degrees)
    inverse = np.linalg.inv(h)
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, hh - 1, 1], [0, hh - 1, 1]], float) @ inverse.T
    corners = corners[:, :2] / corners[:, 2:]
    assert (corners >= -1e-6).all() and (corners[:, 0] <= 599 + 1e-6).all() and (corners[:, 1] <= 399 + 1e-6).all()
    column = np.array([[300, y, 1] for y in (0, 200, 399)], float) @ h.T
    xs = column[:, 0] / column[:, 2]
    assert np.ptp(xs) < 1e-6  # a vertical line of the photo stays vertical
    near, far = (0, 599) if degrees > 0 else (599, 0)
    scale = [np.hypot(*np.diff((np.array([[x, 100, 1], [x, 300, 1]], float) @ h.T)[:, :2]
                              / (np.array([[x, 100, 1], [x, 300, 1]], float) @ h.T)[:, 2:], axis=0)[0])
             for x in (near, far)]
    assert scale[0] != pytest.approx(scale[1], rel=0.05)  # one side nearer the camera than the other


def test_a_turn_that_leaves_nothing_to_see_is_refused():
    with pytest.raises(ValueError, match="no usable view"):
        tilt_homography(600, 400, 89.0)
