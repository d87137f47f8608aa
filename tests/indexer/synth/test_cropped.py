"""Cropped registry photos: the same bark under every light, the same bytes for the same seed."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from indexer.synth.cropped import Shot, render_cropped_surface


def _grey(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)


def test_a_surface_renders_byte_identically_from_its_seed_and_shots():
    shots = [Shot("standard", "front", 0), Shot("harsh", "left", 2)]
    assert render_cropped_surface(3, 17, shots) == render_cropped_surface(3, 17, shots)


def test_shots_of_one_surface_differ_in_light_and_are_bark_sized_crops():
    entry, photos = render_cropped_surface(3, 5, [Shot("standard", "front", 0), Shot("standard", "right", 1),
                                                  Shot("random", pose=2)])
    assert [p["shot"] for p in entry["photos"]] == ["standard-front_0", "standard-right_1", "random_2"]
    greys = [_grey(p) for p in photos]
    for grey, shot in zip(greys, entry["photos"]):
        assert grey.shape[::-1] == tuple(shot["size"])
        assert 600 <= grey.shape[1] <= 950 and 3.0 < grey.shape[1] / grey.shape[0] < 3.8  # the 50.5 × 15 cm window
        assert grey.std() > 10  # lit relief, not a flat field
    assert entry["family"] in ("elm", "redpine", "lenticel", "birch", "blocky")


def test_other_surfaces_are_other_bark():
    a = _grey(render_cropped_surface(3, 1, [Shot("standard", "front", 0)])[1][0])
    b = _grey(render_cropped_surface(3, 2, [Shot("standard", "front", 0)])[1][0])
    assert a.shape != b.shape or not np.array_equal(a, b)


def test_unknown_conditions_and_lights_are_refused():
    with pytest.raises(ValueError, match="condition"):
        Shot("noon")
    with pytest.raises(ValueError, match="light"):
        Shot("standard", "behind")
