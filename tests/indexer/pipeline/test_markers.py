"""Marker detection with the thesis's retries, on synthetic frame photos."""

from __future__ import annotations

import cv2

from indexer.core.imageio import read_image
from indexer.pipeline.markers import detect_markers
from tests.indexer.pipeline.conftest import manifest_of, over_marker

COVERED_ID = 2


def test_a_washed_out_marker_is_recovered_by_a_retry(synth_small):
    image = read_image(synth_small / manifest_of(synth_small)["surfaces"][0]["images"][0]["file"])
    washed = over_marker(image, COVERED_ID, 2.2, lambda v: 230.0 + 0.1 * v)  # glare: 25 grey levels left
    result = detect_markers(cv2.cvtColor(washed, cv2.COLOR_BGR2GRAY))
    assert not result.missing
    assert result.tries[:3] == ["plain", "subtract-65", "subtract-100"]
    assert result.found_by[COVERED_ID] not in ("plain",) and result.found_by[0] == "plain"
