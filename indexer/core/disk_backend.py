"""The pretrained peers' descriptor backends in `barkid eval` (offline only: torch and kornia, the
`train` extra; the service never serves them): DISK here, ALIKED in `indexer.core.aliked_backend`.

Each network is a peer two ways:
- with its own keypoints (`disk`, `aliked`): it detects and describes in one pass, so
  `compute_signature` asks it for both (`detects_keypoints`); its keypoints then go through the
  same bark rule as SIFT's (at least ``conf.border`` pixels inside the bark, plus the size margin
  of a nominal keypoint size) and the same cap γ, strongest first (`OwnKeypointsBackend`);
- at SIFT's keypoints (`disk-sift`, `aliked-sift`): the signature pipeline detects SIFT's γ
  keypoints as for SIFT, and the network describes them from the unblurred downsized image
  (`AtSiftKeypointsBackend`), so the descriptor alone differs from SIFT's.
"""

from __future__ import annotations

import numpy as np

PEER_KEYPOINT_SIZE = 16.0  # the peers give no scale; a nominal diameter (px) for drawing and the bark margin
OVERSAMPLE = 4  # own keypoints asked for per kept one, so that the bark rule still leaves γ beside a surround


def keep_on_bark(xy: np.ndarray, allowed: np.ndarray, conf) -> np.ndarray:
    """Indices of xy (N, 2) (strongest first) that the bark rule keeps, at most γ: the distance to
    non-bark allowed (h, w) f32 at the point is at least border + size_margin × the nominal size."""
    ix = np.clip(np.round(xy[:, 0]).astype(int), 0, allowed.shape[1] - 1)
    iy = np.clip(np.round(xy[:, 1]).astype(int), 0, allowed.shape[0] - 1)
    margin = conf.border + conf.size_margin * PEER_KEYPOINT_SIZE
    return np.flatnonzero(allowed[iy, ix] >= margin)[: conf.max_keypoints]


class OwnKeypointsBackend:
    """A peer with its own keypoints: `detect_and_describe(small (h, w) u8, allowed (h, w) f32
    distance to non-bark, conf) -> (keypoints (N, 4) f32 (x, y, size, angle 0) in small's frame,
    descriptors (N, 128) f32)`. `features(grey, max_keypoints) -> (xy, scores, descriptors)`."""

    reads_blurred = False
    detects_keypoints = True

    def __init__(self, name: str, features) -> None:
        self.name = name
        self._features = features
        self.model_id = features.model_id

    def describe(self, grey: np.ndarray, keypoints: np.ndarray, patch_mode: str | None = None) -> np.ndarray:
        raise ValueError(f"{self.name} describes its own keypoints only: use detect_and_describe "
                         f"(or {self.name}-sift for SIFT's keypoints)")

    def detect_and_describe(self, small: np.ndarray, allowed: np.ndarray, conf) -> tuple[np.ndarray, np.ndarray]:
        xy, _scores, descriptors = self._features(small, max_keypoints=OVERSAMPLE * conf.max_keypoints)
        keep = keep_on_bark(xy, allowed, conf)
        keypoints = np.zeros((len(keep), 4), np.float32)
        keypoints[:, :2] = xy[keep]
        keypoints[:, 2] = PEER_KEYPOINT_SIZE
        return keypoints, np.ascontiguousarray(descriptors[keep], np.float32)


class AtSiftKeypointsBackend:
    """A peer describing SIFT's keypoints: `describe(grey (h, w) u8 unblurred, keypoints (N, 4) in
    grey's frame) -> (N, 128) f32` unit rows, from `features.describe_at(grey, xy (N, 2))`."""

    reads_blurred = False

    def __init__(self, name: str, features) -> None:
        self.name = name
        self._features = features
        self.model_id = f"{features.model_id}@sift"  # its own cache rows: not the own-keypoints signatures

    def describe(self, grey: np.ndarray, keypoints: np.ndarray, patch_mode: str | None = None) -> np.ndarray:
        kp = np.asarray(keypoints, np.float32).reshape(-1, 4)
        return self._features.describe_at(grey, kp[:, :2])


def make_peer_backend(name: str):
    """The backend of a pretrained peer: "disk" | "disk-sift" | "aliked" | "aliked-sift"
    (ImportError without torch / kornia, FileNotFoundError without the wheel's weights)."""
    network, _, keypoints = name.partition("-")
    if network == "disk":
        from models.disk import DiskFeatures  # torch and kornia: the `train` extra

        features = DiskFeatures()
    elif network == "aliked":
        from indexer.core.aliked_backend import aliked_features

        features = aliked_features()
    else:
        raise ValueError(f"unknown peer {name!r}")
    if keypoints == "sift":
        return AtSiftKeypointsBackend(name, features)
    if keypoints:
        raise ValueError(f"unknown peer {name!r}")
    return OwnKeypointsBackend(name, features)
