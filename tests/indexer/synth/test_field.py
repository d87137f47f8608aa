"""Field photos (`indexer.synth.field`): the camera's geometry and a phone's degradations."""

from __future__ import annotations

import numpy as np
import pytest

from indexer.core.imageio import decode_image
from indexer.synth.cropped import Shot
from indexer.synth.field import FieldShot, field_homography, render_field_surface

SIDE = Shot("standard", "left", 2)


def test_a_square_on_camera_at_the_enrolled_distance_sees_the_window_at_15_px_per_cm():
    homography, out = field_homography(FieldShot(SIDE), (400, 800), np.zeros(2))
    assert out == (758, 225)
    # 1 cm on the relief (20 px at 20 px/cm) is 15 photo pixels, and the centre maps to the centre
    centre = homography @ np.array([399.5, 199.5, 1.0])
    step = homography @ np.array([419.5, 199.5, 1.0])
    assert np.allclose(centre[:2] / centre[2], [(758 - 1) / 2, (225 - 1) / 2])
    assert np.isclose(step[0] / step[2] - centre[0] / centre[2], 15.0)


def test_twice_as_far_halves_the_scale_and_a_turned_camera_foreshortens_one_axis():
    def scale(shot: FieldShot) -> tuple[float, float]:
        h, _ = field_homography(shot, (400, 800), np.zeros(2))
        p = [h @ np.array(v) for v in ([399.5, 199.5, 1], [400.5, 199.5, 1], [399.5, 200.5, 1])]
        p = [q[:2] / q[2] for q in p]
        return float(np.linalg.norm(p[1] - p[0])), float(np.linalg.norm(p[2] - p[0]))

    assert np.allclose(scale(FieldShot(SIDE, distance=2.0)), (0.375, 0.375))
    yaw_x, yaw_y = scale(FieldShot(SIDE, yaw_deg=50.0))
    assert yaw_x == pytest.approx(0.75 * np.cos(np.radians(50)), rel=1e-3) and yaw_y == pytest.approx(0.75)
    pitch_x, pitch_y = scale(FieldShot(SIDE, pitch_deg=35.0))
    assert pitch_x == pytest.approx(0.75) and pitch_y == pytest.approx(0.75 * np.cos(np.radians(35)), rel=1e-3)


def test_the_same_surface_is_the_same_bark_in_every_shot_and_degradations_change_only_their_photo():
    shots = [FieldShot(SIDE), FieldShot(SIDE, roll_deg=90), FieldShot(SIDE, occluded=0.5),
             FieldShot(SIDE, light=1 / 16), FieldShot(SIDE, defocus_px=3.0)]
    entry, photos = render_field_surface(0, 2, shots)
    again, first = render_field_surface(0, 2, shots[:1])
    assert first[0] == photos[0] and again["family"] == entry["family"]
    plain, rolled, occluded, dark, defocused = (decode_image(p).astype(np.float32) for p in photos)
    assert rolled.shape == (758, 225, 3) and np.abs(np.rot90(plain) - rolled).mean() < 4.0  # JPEG blocks differ
    # half the photo hidden under one flat object: its half shows no bark texture
    halves = (occluded[:, :379], occluded[:, 379:]) if occluded[:, :10].std() < 5 or occluded[:, -10:].std() < 5 \
        else (occluded[:112], occluded[113:])
    assert min(h.std() for h in halves) < 0.5 * plain.std()
    # low light: about as bright once the gain brought it back, noisier
    assert abs(dark.mean() - plain.mean()) < 0.2 * plain.mean()
    assert np.abs(np.diff(dark, axis=1)).mean() > np.abs(np.diff(plain, axis=1)).mean()
    assert np.abs(np.diff(defocused, axis=1)).mean() < 0.7 * np.abs(np.diff(plain, axis=1)).mean()


def test_a_roll_that_is_not_a_quarter_turn_is_refused():
    with pytest.raises(ValueError, match="multiple of 90"):
        FieldShot(SIDE, roll_deg=45)


def test_a_phone_pixel_count_renders_the_same_view_with_more_pixels():
    import cv2

    _, (small, large) = render_field_surface(0, 2, [FieldShot(SIDE), FieldShot(SIDE, px_scale=3.0)])
    small_px, large_px = decode_image(small).astype(np.float32), decode_image(large)
    assert large_px.shape == (675, 2272, 3)
    reduced = cv2.resize(large_px, (758, 225), interpolation=cv2.INTER_AREA).astype(np.float32)
    grey_small, grey_reduced = small_px.mean(axis=2), reduced.mean(axis=2)
    # the same bark in the same place: the two views correlate far above two unrelated crops
    same = np.corrcoef(grey_small.ravel(), grey_reduced.ravel())[0, 1]
    shifted = np.corrcoef(grey_small[:, :-80].ravel(), grey_reduced[:, 80:].ravel())[0, 1]
    assert same > 0.6 and same > shifted + 0.3
    with pytest.raises(ValueError, match="px_scale"):
        FieldShot(SIDE, px_scale=0.0)
