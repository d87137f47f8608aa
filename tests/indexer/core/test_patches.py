from pathlib import Path

import cv2
import numpy as np

from indexer.core.patches import PatchConf, extract_patches, transfer_keypoints


def _texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.random((400, 400)).astype(np.float32)
    return cv2.normalize(cv2.GaussianBlur(noise, (0, 0), 3), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def test_oriented_patches_are_invariant_to_rotation_and_scale_of_the_photo():
    image = _texture()
    kp = np.array([[200, 200, 8.0, 0.0], [180, 230, 6.0, 45.0]], np.float32)
    # A similarity: rotate 30 degrees and zoom 1.3 about the centre.
    affine = cv2.getRotationMatrix2D((200, 200), 30, 1.3)
    warped = cv2.warpAffine(image, affine, (400, 400), flags=cv2.INTER_LINEAR)
    homography = np.vstack([affine, [0, 0, 1]])
    kp_warped = transfer_keypoints(kp, homography)
    assert np.allclose(kp_warped[:, 2], kp[:, 2] * 1.3, rtol=1e-3)
    conf = PatchConf(orientation="keypoint")
    original = extract_patches(image, kp, conf).astype(np.float32)
    moved = extract_patches(warped, kp_warped, conf).astype(np.float32)
    error = np.abs(original - moved)[:, 8:-8, 8:-8].mean()
    print("mean abs difference after rotation+zoom:", error)
    assert error < 4.0


def test_cutting_through_a_homography_equals_cutting_the_warped_photo():
    image = _texture(1)
    homography = np.array([[1.1, 0.1, 5], [-0.05, 0.95, 3], [1e-4, 0, 1]])
    warped = cv2.warpPerspective(image, homography, (400, 400))
    kp = np.array([[150, 160, 7.0, 20.0]], np.float32)
    through = extract_patches(warped, kp, homography=homography).astype(np.float32)
    assert through.shape == (1, 64, 64)
    reference = extract_patches(image, kp).astype(np.float32)
    if np.abs(through - reference)[:, 8:-8, 8:-8].mean() > np.abs(through - reference[:, ::-1, ::-1])[:, 8:-8, 8:-8].mean():
        reference = reference[:, ::-1, ::-1]  # the structure axis is defined modulo a half turn
    assert np.abs(through - reference)[:, 8:-8, 8:-8].mean() < 6.0


def test_thesis_patches_are_axis_aligned_and_fixed_size():
    image = _texture(2)
    conf = PatchConf(mode="thesis")
    a = extract_patches(image, np.array([[200, 200, 3.0, 0.0]], np.float32), conf)
    b = extract_patches(image, np.array([[200, 200, 30.0, 90.0]], np.float32), conf)
    assert np.array_equal(a, b)
    assert np.array_equal(a[0], image[168:232, 168:232])


def _oriented_texture(seed: int = 3) -> np.ndarray:
    """Furrow-like texture: strongly anisotropic, like elm bark."""
    rng = np.random.default_rng(seed)
    noise = rng.random((400, 400)).astype(np.float32)
    streaks = cv2.GaussianBlur(noise, (0, 0), sigmaX=12, sigmaY=2)
    return cv2.normalize(streaks, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def test_structure_orientation_follows_a_rotation_of_the_photo_modulo_a_half_turn():
    image = _oriented_texture()
    kp = np.array([[200, 200, 10.0, 0.0], [190, 215, 8.0, 77.0]], np.float32)
    affine = cv2.getRotationMatrix2D((200, 200), 35, 1.0)
    rotated = cv2.warpAffine(image, affine, (400, 400), flags=cv2.INTER_LINEAR)
    kp_rotated = transfer_keypoints(kp, np.vstack([affine, [0, 0, 1]]))
    kp_rotated[:, 3] = 123.0  # a detector's angle that is wrong: the structure axis must not care
    conf = PatchConf(orientation="structure")
    a = extract_patches(image, kp, conf).astype(np.float32)
    b = extract_patches(rotated, kp_rotated, conf).astype(np.float32)
    same = np.abs(a - b)[:, 12:-12, 12:-12].mean(axis=(1, 2))
    flipped = np.abs(a - b[:, ::-1, ::-1])[:, 12:-12, 12:-12].mean(axis=(1, 2))
    assert np.all(np.minimum(same, flipped) < 6.0), (same, flipped)


def test_structure_orientation_does_not_change_when_gradients_flip_sign():
    # A lamp moved from the left to the right flips the sign of shading gradients.
    image = _oriented_texture(4)
    kp = np.array([[200, 200, 9.0, 0.0]], np.float32)
    conf = PatchConf()
    from indexer.core.patches import structure_oriented

    a = structure_oriented(image, kp, conf)[0, 3]
    b = structure_oriented(255 - image, kp, conf)[0, 3]
    assert abs(((a - b) + 90) % 180 - 90) < 1.0


def test_keypoint_orientation_mode_keeps_the_detector_angle():
    image = _oriented_texture(5)
    kp = np.array([[200, 200, 9.0, 40.0]], np.float32)
    conf = PatchConf(orientation="keypoint")
    rotated_kp = kp.copy()
    rotated_kp[0, 3] = 130.0
    assert not np.array_equal(extract_patches(image, kp, conf), extract_patches(image, rotated_kp, conf))


def test_many_keypoints_in_one_call_and_a_patch_does_not_depend_on_its_neighbours():
    image = _texture(6)
    rng = np.random.default_rng(0)
    kp = np.c_[rng.uniform(60, 340, (1200, 2)), rng.uniform(2, 30, 1200), rng.uniform(0, 360, 1200)].astype(np.float32)
    together = extract_patches(image, kp)
    assert together.shape == (1200, 64, 64)
    alone = np.stack([extract_patches(image, kp[i : i + 1])[0] for i in (0, 17, 1199)])
    assert np.array_equal(together[[0, 17, 1199]], alone)


def test_keypoint_angles_follow_opencv_sift_on_a_rotated_photo():
    # cv2.SIFT's angle is clockwise on screen: carried through a rotation by our convention, the
    # keypoints of the photo must land on the rotated photo's own keypoints with their angles,
    # and the patches cut with those angles must be the same. With the angle read the other way
    # round, (cos a, −sin a), the angles disagree by twice the rotation.
    image = _texture(7)
    affine = cv2.getRotationMatrix2D((200, 200), 30, 1.0)
    rotated = cv2.warpAffine(image, affine, (400, 400), flags=cv2.INTER_LINEAR)
    sift = cv2.SIFT_create()
    to_array = lambda kps: np.array([(k.pt[0], k.pt[1], k.size, k.angle) for k in kps], np.float32)
    kp_a, kp_b = to_array(sift.detect(image, None)), to_array(sift.detect(rotated, None))
    carried = transfer_keypoints(kp_a, np.vstack([affine, [0, 0, 1]]))
    inside = np.all((carried[:, :2] > 100) & (carried[:, :2] < 300), axis=1)
    carried, kp_a = carried[inside], kp_a[inside]
    distance = np.linalg.norm(carried[:, None, :2] - kp_b[None, :, :2], axis=2)
    turn = np.abs((carried[:, None, 3] - kp_b[None, :, 3] + 180) % 360 - 180)
    # the same place and scale; of SIFT's repeated keypoints there, the one with the nearest angle
    candidates = (distance < 1.5) & (np.abs(np.log(kp_b[None, :, 2] / carried[:, None, 2])) < 0.2)
    found = candidates.any(axis=1)
    assert found.sum() >= 20
    best = np.where(candidates, turn, np.inf).argmin(axis=1)[found]
    angle_error = turn[np.flatnonzero(found), best]
    assert np.median(angle_error) < 5.0, np.median(angle_error)
    conf = PatchConf(orientation="keypoint")
    a = extract_patches(image, kp_a[found], conf).astype(np.float32)
    b = extract_patches(rotated, kp_b[best], conf).astype(np.float32)
    same = np.abs(a - b)[:, 8:-8, 8:-8].mean(axis=(1, 2))
    assert np.median(same) < 6.0, np.median(same)


def test_structure_orientation_still_cuts_the_patches_the_shipped_models_were_trained_on():
    # Models whose export report says orientation "structure" were trained on structure-oriented
    # patches whose first cut reads the angle counter-clockwise; the fixture holds patches cut by
    # that code (git 72f9563) from this texture.
    image = _oriented_texture(3)
    kp = np.array([[200, 200, 10.0, 0.0], [150, 230, 8.0, 77.0], [260, 180, 4.0, 200.0],
                   [120, 140, 20.0, 315.0]], np.float32)
    recorded = np.load(Path(__file__).parent / "data" / "structure_oriented_patches_v1.npy")
    now = extract_patches(image, kp, PatchConf(orientation="structure"))
    assert np.abs(now.astype(int) - recorded.astype(int)).max() <= 1  # interpolation rounding only
