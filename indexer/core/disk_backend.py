"""The DISK descriptor backend: a peer in `barkid eval --descriptor disk` (offline only; the
service never serves it), with its own keypoints instead of SIFT's.

Unlike the other backends, DISK detects and describes in one pass, so `compute_signature` asks it
for both (`detects_keypoints`); its keypoints then go through the same bark rule as SIFT's (at
least ``conf.border`` pixels inside the bark) and the same cap γ, strongest first.
"""

from __future__ import annotations

import numpy as np

DISK_KEYPOINT_SIZE = 16.0  # DISK gives no scale; a nominal diameter (px) for drawing and the bark margin


class DiskBackend:
    """`detect_and_describe(small (h, w) u8, allowed (h, w) f32 distance to non-bark, conf)
    -> (keypoints (N, 4) f32 (x, y, size, angle 0) in small's frame, descriptors (N, 128) f32)`."""

    name = "disk"
    reads_blurred = False
    detects_keypoints = True

    def __init__(self) -> None:
        from models.disk import DiskFeatures  # torch and kornia: the `train` extra

        self._features = DiskFeatures()
        self.model_id = self._features.model_id

    def describe(self, grey: np.ndarray, keypoints: np.ndarray, patch_mode: str | None = None) -> np.ndarray:
        raise ValueError("DISK describes its own keypoints only: use detect_and_describe")

    def detect_and_describe(self, small: np.ndarray, allowed: np.ndarray, conf) -> tuple[np.ndarray, np.ndarray]:
        # Ask for more than γ so that the bark rule still leaves γ where the crop has a surround.
        xy, _scores, descriptors = self._features(small, max_keypoints=4 * conf.max_keypoints)
        ix = np.clip(np.round(xy[:, 0]).astype(int), 0, allowed.shape[1] - 1)
        iy = np.clip(np.round(xy[:, 1]).astype(int), 0, allowed.shape[0] - 1)
        margin = conf.border + conf.size_margin * DISK_KEYPOINT_SIZE
        keep = np.flatnonzero(allowed[iy, ix] >= margin)[: conf.max_keypoints]
        keypoints = np.zeros((len(keep), 4), np.float32)
        keypoints[:, :2] = xy[keep]
        keypoints[:, 2] = DISK_KEYPOINT_SIZE
        return keypoints, np.ascontiguousarray(descriptors[keep], np.float32)
