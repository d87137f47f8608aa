"""A phone photo of a printed sheet: the rendering of `barkid frame` (a PNG of the page) laid on
bark, its window cut out, photographed with the renderer's camera model (`indexer.synth.scene`:
pinhole pose, defocus and hand-shake blur, exposure, white balance, vignetting, sensor noise).
What a user's first photo of their printed frame looks like, with the true homography known.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from indexer.synth.relief import fractal
from indexer.synth.scene import NOMINAL_PHOTO_PX_PER_CM, Pose, optics_in_r, photo_scale, pose_homography, sensor

PAPER_ALBEDO = 0.85
BARK_BGR = np.array([0.06, 0.09, 0.12], np.float32)  # linear albedo of brown bark


@dataclass(frozen=True)
class _Plane:
    """What `pose_homography` reads of a layout: the plane's size in pixels and its resolution."""

    width: int
    height: int
    px_per_cm: float


def _sheet_radiance(sheet: np.ndarray, px_per_cm: float, window_px: np.ndarray | None,
                    rng: np.random.Generator) -> np.ndarray:
    """Linear radiance (H, W, 3) float32 of the sheet under one soft lamp, the window showing bark."""
    albedo = (sheet.astype(np.float32) / 255.0) ** 2.2 * PAPER_ALBEDO
    shape = sheet.shape[:2]
    if window_px is not None:
        inside = np.zeros(shape, np.uint8)
        cv2.fillConvexPoly(inside, np.round(window_px).astype(np.int32), 1)
        bark = BARK_BGR * np.exp(0.6 * fractal(rng, shape, 0.4 * px_per_cm, 2.0 * px_per_cm, 3))[..., None]
        albedo = np.where(inside[..., None] > 0, bark, albedo)
    angle = rng.uniform(0, 2 * math.pi)
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    ramp = (xs * math.cos(angle) + ys * math.sin(angle)) / max(shape)
    shading = 0.85 + 0.25 * (ramp - ramp.mean())
    return (albedo * shading[..., None]).astype(np.float32)


def photograph_sheet(sheet: np.ndarray, px_per_cm: float, window_px: np.ndarray | None = None,
                     size: tuple[int, int] = (2000, 1500), seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Photograph a sheet (H, W, 3) uint8 BGR of `px_per_cm` pixels per cm, hand-held (rotation
    ±25°, tilt ±20°, the sheet filling 65–85 % of the photo's width). window_px (4, 2): the cut-out
    window in sheet pixels, where the bark shows. -> (photo (h, w, 3) uint8 BGR, H (3, 3) sheet
    pixels -> photo pixels)."""
    rng = np.random.default_rng(np.random.SeedSequence([20_261_225, seed]))
    w, h = size
    plane = _Plane(sheet.shape[1], sheet.shape[0], float(px_per_cm))
    corners = np.array([[0, 0], [plane.width - 1, 0], [plane.width - 1, plane.height - 1], [0, plane.height - 1]],
                       np.float64)
    fill = plane.width / px_per_cm * NOMINAL_PHOTO_PX_PER_CM * photo_scale(size) / w
    for _ in range(100):
        pose = Pose(rotation_deg=float(rng.uniform(-25, 25)), scale=float(rng.uniform(0.65, 0.85)) / fill,
                    tilt_x_deg=float(rng.uniform(-20, 20)), tilt_y_deg=float(rng.uniform(-20, 20)),
                    shift_px=(float(rng.normal(0, 0.02 * w)), float(rng.normal(0, 0.02 * h))))
        H = pose_homography(plane, pose, size)
        seen = cv2.perspectiveTransform(corners.reshape(-1, 1, 2), H).reshape(-1, 2)
        if (seen >= 0).all() and (seen[:, 0] < w).all() and (seen[:, 1] < h).all():
            break
    else:
        raise RuntimeError(f"cannot fit the sheet into a {w}x{h} photo")
    radiance = _sheet_radiance(sheet, px_per_cm, window_px, rng)
    ratio = px_per_cm / (NOMINAL_PHOTO_PX_PER_CM * photo_scale(size) * pose.scale)  # sheet px per photo px
    source, _ = optics_in_r(radiance, ratio, photo_scale(size), rng)
    background = tuple(float(v) for v in BARK_BGR * 0.8)
    photo = cv2.warpPerspective(source, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=background)
    return sensor(photo, float(rng.uniform(0.8, 1.0)), rng), H
