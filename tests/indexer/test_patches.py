import cv2
import numpy as np

from indexer.patches import PatchConf, extract_patches, transfer_keypoints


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
    original = extract_patches(image, kp).astype(np.float32)
    moved = extract_patches(warped, kp_warped).astype(np.float32)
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
    assert np.abs(through - reference)[:, 8:-8, 8:-8].mean() < 6.0


def test_thesis_patches_are_axis_aligned_and_fixed_size():
    image = _texture(2)
    conf = PatchConf(mode="thesis")
    a = extract_patches(image, np.array([[200, 200, 3.0, 0.0]], np.float32), conf)
    b = extract_patches(image, np.array([[200, 200, 30.0, 90.0]], np.float32), conf)
    assert np.array_equal(a, b)
    assert np.array_equal(a[0], image[168:232, 168:232])
