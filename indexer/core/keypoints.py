"""SIFT keypoints on bark: the one detector of the project.

Query and enrolled photos (`indexer.core.signatures`) and the training points of the Bark-Aligned
tuples (`indexer.pipeline.bark_aligned`) are found by `detect_keypoints` on an image made by
`prepare`: the grey image downsized by φ or to the working size (area interpolation), blurred by
σ, and OpenCV's SIFT at a DoG contrast threshold. The same photo at the same settings therefore gives the same keypoints
(x, y, size, angle) bit for bit on both sides, which is what lets the models be trained on patches
cut around the keypoints a query will have (tests/indexer/core/test_keypoints.py).

A keypoint is kept on bark when the bark-distance map at its pixel (the distance to the nearest
non-bark pixel) is at least ``border + size_margin * size``. Where the two callers choose
differently, because what they have stored depends on it, the choice is a parameter:

- ``exact_distance``: the exact Euclidean distance, reaching past the image edge (training
  points), or OpenCV's 5×5 approximation with the image's outermost pixels counted as non-bark
  (signatures: every stored signature's keypoints were chosen on it);
- ``detector_mask``: whether OpenCV's detector is also given the bark mask, which drops the
  keypoints off bark whatever the border (training points); signatures filter by the distance
  map alone;
- ``max_keypoints``: the γ strongest, in a canonical order (signatures), or None: every keypoint
  in the detector's own order (training points, which `barkid align` thins by response itself).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np

OPENCV_CONTRAST_THRESHOLD = 0.04  # cv2.SIFT_create's default

_LOCAL = threading.local()


def sift(contrast_threshold: float = OPENCV_CONTRAST_THRESHOLD) -> cv2.SIFT:
    """This thread's OpenCV SIFT for a contrast threshold (one per thread: the service describes
    photos concurrently and OpenCV does not promise that one Feature2D object may be used from
    several threads). The threshold only moves detection; `compute` is the same for every one."""
    cache = getattr(_LOCAL, "sift", None)
    if cache is None:
        cache = _LOCAL.sift = {}
    detector = cache.get(contrast_threshold)
    if detector is None:
        detector = cache[contrast_threshold] = cv2.SIFT_create(contrastThreshold=contrast_threshold)
    return detector


def bark_distance(bark: np.ndarray, *, exact: bool) -> np.ndarray:
    """Distance of every pixel to the nearest non-bark pixel, 0 off bark. bark (h, w) u8
    (non-zero = bark) -> (h, w) float32.

    exact: the exact Euclidean distance, the pixels just outside the image counted as non-bark;
    else OpenCV's 5×5 approximation with the image's own outermost pixels counted as non-bark
    (the signatures' map)."""
    if exact:
        padded = cv2.copyMakeBorder(bark, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
        return cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    ringed = bark.copy()
    ringed[0, :] = ringed[-1, :] = 0
    ringed[:, 0] = ringed[:, -1] = 0
    return cv2.distanceTransform(ringed, cv2.DIST_L2, 5)


@dataclass
class PreparedImage:
    """The detector's input for one photo, in the downsized frame. small, blurred (h, w) u8;
    allowed (h, w) f32: its bark-distance map; scale (sx, sy): input pixels per downsized pixel."""

    small: np.ndarray
    blurred: np.ndarray
    allowed: np.ndarray
    scale: tuple[float, float]


def working_factor(width: int, height: int, phi: float = 1.0, max_side: int | None = None) -> float:
    """The downsize factor from a (width, height) photo to the detector's frame: φ, or more where
    the long side would still exceed `max_side` (None = no limit), so that SIFT's cost and memory
    stay bounded whatever the photo's size."""
    if max_side is not None and max(width, height) / phi > max_side:
        return max(width, height) / max_side
    return phi


def prepare(grey: np.ndarray, mask: np.ndarray | None, *, phi: float = 1.0, sigma: float = 0.0,
            exact_distance: bool, max_side: int | None = None) -> PreparedImage:
    """Downsize by φ, or further to a long side of `max_side` (`working_factor`; area
    interpolation; a factor of 1 keeps the image), blur by σ (0 = none) and map the distance to
    non-bark. grey (H, W) u8; mask (H, W) or (H, W, 1+) u8, non-zero = bark, or None = all bark
    (downsized with the image and cut at half)."""
    h, w = grey.shape
    if mask is not None:
        mask = np.asarray(mask)
        if mask.ndim == 3:
            mask = mask[:, :, 0]
        if mask.shape != grey.shape:
            raise ValueError(f"mask shape {mask.shape} differs from the image's {grey.shape}")
    factor = working_factor(w, h, phi, max_side)
    size = (max(1, int(round(w / factor))), max(1, int(round(h / factor))))
    small = grey if size == (w, h) else cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    blurred = cv2.GaussianBlur(small, (0, 0), sigmaX=sigma) if sigma > 0 else small
    if mask is None:
        bark = np.full(small.shape, 255, np.uint8)
    else:
        bark = (mask > 0).astype(np.uint8) * 255
        if size != (w, h):
            bark = cv2.resize(bark, size, interpolation=cv2.INTER_AREA)
            bark = np.where(bark >= 128, 255, 0).astype(np.uint8)
    allowed = bark_distance(bark, exact=exact_distance)
    return PreparedImage(small, blurred, allowed, (w / size[0], h / size[1]))


@dataclass
class Keypoints:
    """SIFT keypoints of one prepared image. keypoints (N, 4) float32 (x, y, size, angle) in its
    frame; response (N,) float32; border_distance (N,) float32: `allowed` at each one's pixel."""

    keypoints: np.ndarray
    response: np.ndarray
    border_distance: np.ndarray

    def __len__(self) -> int:
        return int(len(self.keypoints))

    def take(self, index: np.ndarray) -> Keypoints:
        """The keypoints at `index` (a boolean mask (N,) or indices), in that order."""
        return Keypoints(self.keypoints[index], self.response[index], self.border_distance[index])


def on_bark(found: Keypoints, border: float, size_margin: float = 0.0) -> np.ndarray:
    """Which keypoints lie at least ``border + size_margin * size`` pixels inside the bark, so that
    their patch or SIFT support stays on bark. -> (N,) bool."""
    needed = border + size_margin * found.keypoints[:, 2].astype(np.float64)
    return found.border_distance >= needed


def detect_keypoints(prepared: PreparedImage, *, contrast_threshold: float, border: float = 0.0,
                     size_margin: float = 0.0, max_keypoints: int | None = None,
                     detector_mask: bool = False) -> Keypoints:
    """SIFT keypoints of the blurred image that lie on bark (`on_bark`).

    With max_keypoints, the that many strongest in order of decreasing response, ties broken by
    position, size and angle (deterministic whatever order OpenCV found them in); with None,
    every one in OpenCV's order. detector_mask: OpenCV is also given the bark mask (see the
    module notes)."""
    mask = (prepared.allowed > 0).astype(np.uint8) if detector_mask else None
    cv_kps = sift(contrast_threshold).detect(prepared.blurred, mask)
    if not cv_kps:
        empty = np.zeros(0, np.float32)
        return Keypoints(np.zeros((0, 4), np.float32), empty, empty)
    # The one per-keypoint step: OpenCV hands back a list of KeyPoint objects.
    rows = np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response) for k in cv_kps], np.float64)
    h, w = prepared.allowed.shape
    col = np.clip(np.round(rows[:, 0]).astype(int), 0, w - 1)
    row = np.clip(np.round(rows[:, 1]).astype(int), 0, h - 1)
    found = Keypoints(rows[:, :4].astype(np.float32), rows[:, 4].astype(np.float32), prepared.allowed[row, col])
    kept = on_bark(found, border, size_margin)
    rows, found = rows[kept], found.take(kept)
    if max_keypoints is None or len(rows) == 0:
        return found
    rounded = np.round(rows[:, :4], 3)
    order = np.lexsort((rounded[:, 3], rounded[:, 2], rounded[:, 1], rounded[:, 0], -rows[:, 4]))
    return found.take(order[:max_keypoints])
