"""Is a query photo fit to be identified? Measures of one photo and the limits that refuse it
before geometric verification, with the advice to retake it (`check_photo`).

A photo that cannot be identified as taken — too blurred, too dark or too bright, too few
keypoints, too little bark in it — is better answered "take it again" at once than "novel
surface" after GV: the person is still standing at the tree. The limits come from the
field-conditions benchmark (docs/eval/field_photos.md, docs/decisions/photo-checks.md): each sits
below what every photo the service identified there measured, so a refused photo is one it would
have missed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from indexer.core.imageio import photo_size
from indexer.serving.errors import BlurredPhoto, BrightPhoto, DarkPhoto, FewKeypoints, LittleBark

MEASURE_SIDE = 640  # the photo is measured at this longest side (px): the same figure at any resolution
GRID_CELLS = 8  # coverage grid: this many cells along the longest side, square cells


@dataclass(frozen=True)
class PhotoMeasures:
    """sharpness: fine over coarse detail, mean |Laplacian| of the grey photo blurred by σ = 1 px
    over that blurred by σ = 3 px, at `MEASURE_SIDE` (≈ 1 for a flat or blurred photo, 2.5–4 for
    sharp bark; contrast cancels out, and σ = 1 first keeps sensor noise and JPEG blocks out); brightness: mean grey level 0–1; clipped: share of pixels at
    ≥ 250 of 255; keypoints: the signature's; coverage: share of grid cells holding a keypoint."""

    sharpness: float
    brightness: float
    clipped: float
    keypoints: int
    coverage: float

    def to_dict(self) -> dict[str, float]:
        """The measures but the keypoints (counted apart), rounded."""
        return {k: round(float(v), 4) for k, v in asdict(self).items() if k != "keypoints"}


@dataclass(frozen=True)
class PhotoLimits:
    """The least sharpness, brightness range, most clipped share, least keypoints and coverage
    of a photo that is searched."""

    min_sharpness: float
    min_brightness: float
    max_brightness: float
    max_clipped: float
    min_keypoints: int
    min_coverage: float


# From the field-conditions benchmark (docs/decisions/photo-checks.md).
PHOTO_LIMITS = PhotoLimits(min_sharpness=1.4, min_brightness=0.015, max_brightness=0.95, max_clipped=0.8,
                           min_keypoints=75, min_coverage=0.3)


def _grey(image: np.ndarray) -> np.ndarray:
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    side = max(grey.shape[:2])
    if side > MEASURE_SIDE:
        factor = MEASURE_SIDE / side
        grey = cv2.resize(grey, None, fx=factor, fy=factor, interpolation=cv2.INTER_AREA)
    return grey


def measure_photo(image: np.ndarray, keypoints: np.ndarray) -> PhotoMeasures:
    """The measures of a decoded photo (H, W, 3) BGR or (H, W) grey uint8 and its signature's
    keypoints (N, ≥2) float32 (x, y in the photo's pixel frame: the full photo's for a reduced
    decode, `photo_size`)."""
    grey = _grey(image)
    flat = grey.astype(np.float32)
    fine = float(np.mean(np.abs(cv2.Laplacian(cv2.GaussianBlur(flat, (0, 0), 1.0), cv2.CV_32F))))
    coarse = float(np.mean(np.abs(cv2.Laplacian(cv2.GaussianBlur(flat, (0, 0), 3.0), cv2.CV_32F))))
    sharpness = fine / max(coarse, 1e-6) if fine > 1e-6 else 1.0
    w, h = photo_size(image)
    cell = max(h, w) / GRID_CELLS
    cols, rows = max(1, round(w / cell)), max(1, round(h / cell))
    coverage = 0.0
    if len(keypoints):
        xy = np.asarray(keypoints, np.float64)[:, :2]
        cx = np.clip((xy[:, 0] / w * cols).astype(int), 0, cols - 1)
        cy = np.clip((xy[:, 1] / h * rows).astype(int), 0, rows - 1)
        coverage = len(set(zip(cx.tolist(), cy.tolist()))) / (cols * rows)
    return PhotoMeasures(sharpness=sharpness, brightness=float(flat.mean()) / 255.0,
                         clipped=float(np.mean(grey >= 250)), keypoints=int(len(keypoints)), coverage=coverage)


def check_photo(measures: PhotoMeasures, limits: PhotoLimits, name: str, photo: int = 0) -> None:
    """Raise the `UnusablePhoto` the photo's measures call for (the first limit missed, in the order
    light, blur, bark, keypoints: the most specific advice first); nothing when it may be searched."""
    m, lim = measures, limits
    if m.brightness < lim.min_brightness:
        raise DarkPhoto(f"{name}: too dark to identify (mean brightness {m.brightness:.3f}, "
                        f"at least {lim.min_brightness:g} needed)", measured=m.brightness,
                        limit=lim.min_brightness, photo=photo)
    if m.brightness > lim.max_brightness or m.clipped > lim.max_clipped:
        over_mean = m.brightness > lim.max_brightness
        raise BrightPhoto(f"{name}: too bright to identify (" + (
            f"mean brightness {m.brightness:.3f}, at most {lim.max_brightness:g}" if over_mean else
            f"{m.clipped:.0%} of it washed out, at most {lim.max_clipped:.0%}") + ")",
            measured=m.brightness if over_mean else m.clipped,
            limit=lim.max_brightness if over_mean else lim.max_clipped, photo=photo)
    if m.sharpness < lim.min_sharpness:
        raise BlurredPhoto(f"{name}: too blurred to identify (sharpness {m.sharpness:.2f}, at least "
                           f"{lim.min_sharpness:g} needed)", measured=m.sharpness, limit=lim.min_sharpness,
                           photo=photo)
    if m.coverage < lim.min_coverage:
        raise LittleBark(f"{name}: too little bark in the photo (texture in {m.coverage:.0%} of it, at least "
                         f"{lim.min_coverage:.0%} needed)", measured=m.coverage, limit=lim.min_coverage,
                         photo=photo)
    if m.keypoints < lim.min_keypoints:
        raise FewKeypoints(f"{name}: too few keypoints to identify ({m.keypoints}, at least "
                           f"{lim.min_keypoints} needed)", measured=m.keypoints, limit=lim.min_keypoints,
                           photo=photo)
