"""Cutting 64×64 patches around keypoints: the one implementation shared by training data
(Bark-Aligned), enrollment, queries and evaluation, so that patches look the same everywhere.

A keypoint is a row (x, y, size, angle) in OpenCV's convention: pixel coordinates, `size` the
diameter of the detected blob, `angle` in degrees measured clockwise on screen, i.e. the
orientation vector is (cos a, sin a) in image coordinates (y down) — what `cv2.SIFT` returns
(it stores 360° minus its counter-clockwise histogram peak). Read the other way round,
(cos a, −sin a), SIFT-on-our-patches matches only 0.24 of the repeatable keypoints between two
photos (docs/decisions/oriented-patches.md); `tests/indexer/core/test_patches.py` pins the
convention against cv2.SIFT on a rotated photo.

Two modes:
- ``oriented`` (default): the patch is normalised by the keypoint's scale and orientation: its side
  is ``magnify * size`` pixels (clipped to [min_side, max_side]) and its x axis is the keypoint's
  orientation. A rotated or zoomed photo gives the same patch, up to the detector's own error.
  ``orientation="keypoint"`` (default) takes the detector's angle. ``orientation="structure"``
  takes the axis of the patch's structure tensor instead, defined modulo 180° and therefore
  invariant to a sign flip of the gradients; it is kept for the models trained on it (their
  export report says so), which get their own patches bit for bit. SIFT's own angle gives the
  better patches (0.63 against 0.47 of the repeatable keypoints matched by SIFT-on-patches,
  OpenCV's SIFT 0.68, 8 test surfaces: `python benchmarks/correspondences.py DATA --surfaces 8
  --sift-on-patches`; docs/decisions/oriented-patches.md).
- ``thesis``: the thesis's patch, axis-aligned and a fixed ``patch_size`` pixels of the (already
  downsized) image, whatever the keypoint's scale and orientation.

All patches of one call are sampled with a single `cv2.remap`, optionally through a homography
from the keypoints' frame to the image (Bark-Aligned cuts a point of R in each photo this way).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PATCH_SIZE = 64
_REMAP_CHUNK = 500  # cv2.remap maps are limited to SHRT_MAX rows: 500 patches of 64 rows
PATCH_MODES = ("oriented", "thesis")
ORIENTATIONS = ("structure", "keypoint")


@dataclass(frozen=True)
class PatchConf:
    mode: str = "oriented"
    patch_size: int = PATCH_SIZE
    magnify: float = 6.0
    min_side: float = 24.0
    max_side: float = 160.0
    orientation: str = "keypoint"

    def __post_init__(self) -> None:
        if self.mode not in PATCH_MODES:
            raise ValueError(f"unknown patch mode {self.mode!r}; expected one of {PATCH_MODES}")
        if self.orientation not in ORIENTATIONS:
            raise ValueError(
                f"unknown orientation {self.orientation!r}; expected one of {ORIENTATIONS}"
            )


def patch_sides(keypoints: np.ndarray, conf: PatchConf) -> np.ndarray:
    """Side in pixels of each keypoint's patch. keypoints (N, 4) -> (N,) float32."""
    if conf.mode == "thesis":
        return np.full(len(keypoints), float(conf.patch_size), np.float32)
    return np.clip(conf.magnify * keypoints[:, 2], conf.min_side, conf.max_side).astype(np.float32)


def sampling_grid(keypoints: np.ndarray, conf: PatchConf) -> np.ndarray:
    """Sample positions of every patch pixel in the keypoints' frame.

    keypoints (N, 4) -> (N, P, P, 2) float32 (x, y), P = conf.patch_size.
    """
    n, p = len(keypoints), conf.patch_size
    offsets = (np.arange(p, dtype=np.float32) - p / 2.0) / p  # units of the side; centre at pixel p/2
    dx, dy = np.meshgrid(offsets, offsets)  # (P, P): column offset, row offset
    side = patch_sides(keypoints, conf)[:, None, None]
    if conf.mode == "thesis":
        cos = np.ones((n, 1, 1), np.float32)
        sin = np.zeros((n, 1, 1), np.float32)
    else:
        angle = np.deg2rad(keypoints[:, 3]).astype(np.float32)[:, None, None]
        cos, sin = np.cos(angle), np.sin(angle)
    # patch x axis u = (cos, sin), patch y axis v = (-sin, cos), both in y-down image coordinates.
    x = keypoints[:, 0, None, None] + side * (dx * cos - dy * sin)
    y = keypoints[:, 1, None, None] + side * (dx * sin + dy * cos)
    return np.stack([x, y], axis=-1).astype(np.float32)


def apply_homography(points: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """Map points (..., 2) through a 3×3 homography -> (..., 2) float32."""
    flat = points.reshape(-1, 2).astype(np.float64)
    mapped = np.c_[flat, np.ones(len(flat))] @ np.asarray(homography, np.float64).T
    return (mapped[:, :2] / mapped[:, 2:3]).reshape(points.shape).astype(np.float32)


def extract_patches(
    image: np.ndarray,
    keypoints: np.ndarray,
    conf: PatchConf = PatchConf(),
    homography: np.ndarray | None = None,
    border_value: int = 0,
) -> np.ndarray:
    """Cut one patch per keypoint.

    image (H, W) uint8 grey; keypoints (N, 4) float32 in the image's frame, or in another frame
    when `homography` (3×3, that frame -> image) is given. Returns (N, P, P) uint8.
    """
    if image.ndim != 2:
        raise ValueError(f"extract_patches wants a grey image (H, W), got shape {image.shape}")
    keypoints = np.asarray(keypoints, np.float32)
    if conf.mode == "oriented" and conf.orientation == "structure" and len(keypoints):
        keypoints = structure_oriented(image, keypoints, conf, homography, border_value)
    return _cut(image, keypoints, conf, homography, border_value)


def structure_oriented(
    image: np.ndarray,
    keypoints: np.ndarray,
    conf: PatchConf,
    homography: np.ndarray | None = None,
    border_value: int = 0,
) -> np.ndarray:
    """Replace each keypoint's angle by the axis of its patch's structure tensor.

    A first cut gives the gradients; the Gaussian-weighted tensor J = Σ w [gx², gx·gy; gx·gy, gy²]
    has its dominant axis at θ = ½·atan2(2Jxy, Jxx − Jyy) in patch coordinates. This reproduces
    exactly the structure-oriented patches the models trained on them were trained on: the first
    cut is rotated by −a (the angle read counter-clockwise), and of the axis's two directions the
    one pointing up the image is kept. keypoints (N, 4) -> (N, 4) float32, same positions and
    sizes, angle in [180, 360) ∪ {0}.
    """
    counter_clockwise = keypoints.copy()
    counter_clockwise[:, 3] = (360.0 - keypoints[:, 3]) % 360.0  # the first cut reads a counter-clockwise
    first = _cut(image, counter_clockwise, conf, homography, border_value).astype(np.float32)
    gy, gx = np.gradient(first, axis=(1, 2))
    p = conf.patch_size
    r = (np.arange(p, dtype=np.float32) - p / 2.0) / (p / 4.0)
    weight = np.exp(-0.5 * (r[:, None] ** 2 + r[None, :] ** 2))
    jxx = (weight * gx * gx).sum(axis=(1, 2))
    jyy = (weight * gy * gy).sum(axis=(1, 2))
    jxy = (weight * gx * gy).sum(axis=(1, 2))
    theta = 0.5 * np.degrees(np.arctan2(2.0 * jxy, jxx - jyy))
    oriented = keypoints.copy()
    # the axis at (a_ccw − θ) mod 180 counter-clockwise is its negative read clockwise.
    oriented[:, 3] = (360.0 - (keypoints[:, 3] - theta) % 180.0) % 360.0
    return oriented


def _cut(
    image: np.ndarray,
    keypoints: np.ndarray,
    conf: PatchConf,
    homography: np.ndarray | None,
    border_value: int,
) -> np.ndarray:
    """Sample the patches of `keypoints` as they are (no re-orientation). -> (N, P, P) uint8."""
    p = conf.patch_size
    if len(keypoints) == 0:
        return np.zeros((0, p, p), np.uint8)
    keypoints = np.asarray(keypoints, np.float32)
    grid = sampling_grid(keypoints, conf)
    if homography is not None:
        grid = apply_homography(grid, homography)
    # Downscaling a patch by more than 2× needs a low-pass first, or it aliases. The blur is
    # chosen per patch (by octave of its side / P), so a patch never depends on its neighbours
    # in the call.
    ratio = patch_sides(keypoints, conf) / p
    octave = np.where(ratio > 2.0, np.ceil(np.log2(np.maximum(ratio, 1e-6))), 0).astype(int)
    patches = np.empty((len(keypoints), p, p), np.uint8)
    for level in np.unique(octave):
        source = image if level == 0 else cv2.GaussianBlur(image, (0, 0), sigmaX=0.5 * 2.0**level)
        chosen = np.flatnonzero(octave == level)
        for start in range(0, len(chosen), _REMAP_CHUNK):
            rows = chosen[start : start + _REMAP_CHUNK]
            maps = grid[rows].reshape(-1, p, 2)  # (n*P, P, 2)
            patches[rows] = cv2.remap(
                source, maps[..., 0], maps[..., 1], interpolation=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT, borderValue=border_value,
            ).reshape(len(rows), p, p)
    return patches


def transfer_keypoints(keypoints: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """Carry keypoints (N, 4) through a homography: position mapped, size scaled and angle rotated
    by the homography's local Jacobian at each point. Returns (N, 4) float32 in the target frame.
    """
    kp = np.asarray(keypoints, np.float32)
    if len(kp) == 0:
        return kp.reshape(0, 4)
    centre = apply_homography(kp[:, :2], homography)
    angle = np.deg2rad(kp[:, 3])
    step = np.maximum(kp[:, 2], 1.0)[:, None] * 0.5
    along = kp[:, :2] + step * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    across = kp[:, :2] + step * np.stack([-np.sin(angle), np.cos(angle)], axis=1)
    u = apply_homography(along, homography) - centre
    v = apply_homography(across, homography) - centre
    scale = np.sqrt(np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])) / step[:, 0]
    new_angle = np.rad2deg(np.arctan2(u[:, 1], u[:, 0])) % 360.0
    return np.c_[centre, kp[:, 2] * scale, new_angle].astype(np.float32)
