"""Field photos of one bark surface: how people take them, not square-on in a frame.

A surface's relief is rendered with a wide margin (`FIELD_MARGIN_CM`) so that a camera turned
50° or stepped back 2× still sees bark to the photo's edges, then lit as in `cropped`
(`shot_radiance`) and photographed through a pinhole camera `FIELD_DISTANCE_CM` away at 15 px/cm
(the enrolled photos' scale), turned about the bark's vertical axis (yaw) or horizontal axis
(pitch), nearer or farther (distance), rolled by a multiple of 90° (a phone held sideways or
upside down), then degraded as a phone degrades it: defocus (a disk of `defocus_px`), motion
blur (a line of `motion_px`), low light (`light` of the usual exposure, the phone's gain
bringing the brightness back with the noise), JPEG quality, part of the photo hidden by
something in front of the bark (`occluded`) or showing the scene beside the trunk
(`out_of_frame`). The bark is planar here: a trunk's curvature changes the light
(`shot_radiance`) but not the geometry of the warp.

`px_scale` renders the same view with that many times the pixels on each side (a phone's pixel
count: the service's working-size step then brings the photo down as it does a 12 MP photo);
the blur lengths stay those of the 15 px/cm photo, scaled with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from indexer.core.imageio import encode_jpeg
from indexer.core.naming import FAMILIES
from indexer.synth.cropped import SHOT_CONDITIONS, Shot, shot_radiance, surface_rng, surface_scene
from indexer.synth.dataset import auto_exposure
from indexer.synth.lights import LIGHTS
from indexer.synth.scene import NOMINAL_PHOTO_PX_PER_CM, R_PX_PER_CM, WINDOW_CM, optics_in_r, sensor

FIELD_MARGIN_CM = (30.0, 9.0)  # relief beyond the window (x, y): bark to the edges at 50° or 2× away
FIELD_DISTANCE_CM = 100.0  # the camera's distance at the enrolled photos' scale (15 px/cm)


@dataclass(frozen=True)
class FieldShot:
    """One field photo: the light and hand-held pose of `shot`, then the camera's geometry
    (degrees; `distance` relative to the enrolled photos'), and the degradations."""

    shot: Shot
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: int = 0
    distance: float = 1.0
    defocus_px: float = 0.0
    motion_px: float = 0.0
    light: float = 1.0
    jpeg_quality: int = 92
    occluded: float = 0.0
    out_of_frame: float = 0.0
    px_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.roll_deg % 90:
            raise ValueError(f"roll_deg must be a multiple of 90, got {self.roll_deg}")
        if not (0 < self.distance and 0 < self.light <= 1 and 0 <= self.occluded < 1 and 0 <= self.out_of_frame < 1
                and 0 < self.px_scale):
            raise ValueError(f"distance > 0, light in (0, 1], occluded and out_of_frame in [0, 1), px_scale > 0 "
                             f"needed: {self}")


def field_homography(shot: FieldShot, shape: tuple[int, int], jitter: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """Relief (shape (H, W) R px) -> photo homography (3, 3) of a pinhole camera looking at the
    relief's centre (+ `jitter` (2,) cm) from FIELD_DISTANCE_CM × distance, turned by yaw about
    the bark's vertical axis and pitch about its horizontal one; photo size (w, h) = the window's
    at 15 px/cm (the enrolled photos' size) × `px_scale`."""
    px_per_cm = NOMINAL_PHOTO_PX_PER_CM * shot.px_scale
    k, f = float(R_PX_PER_CM), px_per_cm * FIELD_DISTANCE_CM
    out = (int(round(WINDOW_CM[0] * px_per_cm)), int(round(WINDOW_CM[1] * px_per_cm)))
    to_cm = np.array([[1 / k, 0, -(shape[1] - 1) / (2 * k) - jitter[0]],
                      [0, 1 / k, -(shape[0] - 1) / (2 * k) - jitter[1]], [0, 0, 1]])
    yaw, pitch = math.radians(shot.yaw_deg), math.radians(shot.pitch_deg)
    ry = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]])
    rx = np.array([[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]])
    rotation = rx @ ry
    plane = np.column_stack([rotation[:, 0], rotation[:, 1], [0, 0, FIELD_DISTANCE_CM * shot.distance]])
    camera = np.array([[f, 0, (out[0] - 1) / 2], [0, f, (out[1] - 1) / 2], [0, 0, 1]])
    return camera @ plane @ to_cm, out


def blur_photo(photo: np.ndarray, defocus_px: float, motion_px: float, rng: np.random.Generator) -> np.ndarray:
    """Defocus (a disk of radius `defocus_px`) and motion (a line of `motion_px`, any direction) on
    a photo (H, W, 3) float32."""
    if defocus_px > 0:
        r = defocus_px
        half = int(math.ceil(r))
        yy, xx = np.mgrid[-half:half + 1, -half:half + 1]
        disk = np.clip(r + 0.5 - np.hypot(xx, yy), 0, 1).astype(np.float32)
        photo = cv2.filter2D(photo, -1, disk / disk.sum())
    if motion_px > 0:
        half = int(math.ceil(motion_px / 2)) + 1
        angle = float(rng.uniform(0, math.pi))
        d = np.array([math.cos(angle), math.sin(angle)]) * motion_px / 2
        line = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
        start, end = np.round((half - d) * 16).astype(int), np.round((half + d) * 16).astype(int)
        cv2.line(line, tuple(int(v) for v in start), tuple(int(v) for v in end), 1.0, 1, cv2.LINE_AA, shift=4)
        photo = cv2.filter2D(photo, -1, line / line.sum())
    return photo


def hide_bark(pixels: np.ndarray, occluded: float, out_of_frame: float, rng: np.random.Generator) -> np.ndarray:
    """Part of the photo (H, W, 3) uint8 not bark: a share `occluded` under a flat, slightly shaded
    object (a hand, a leaf, a sign) from a random side, a share `out_of_frame` the blurred scene
    beside the trunk from a random side."""
    h, w = pixels.shape[:2]
    for share, flat in ((occluded, True), (out_of_frame, False)):
        if share <= 0:
            continue
        side = int(rng.integers(4))
        cover = np.zeros((h, w), bool)
        if side < 2:
            cut = int(round(w * share))
            cover[:, :cut] = True
        else:
            cut = int(round(h * share))
            cover[:cut, :] = True
        if side % 2:
            cover = cover[::-1, ::-1]
        if flat:
            colour = rng.uniform(40, 150, 3)
            shading = np.linspace(0.85, 1.15, w, dtype=np.float32)[None, :, None]
            other = np.clip(colour[None, None, :] * shading + rng.normal(0, 2, (h, w, 3)), 0, 255)
        else:
            coarse = rng.uniform(50, 190, (max(2, h // 40), max(2, w // 40), 1)).astype(np.float32)
            tint = rng.uniform(0.8, 1.2, 3).astype(np.float32)
            other = cv2.GaussianBlur(cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC), (0, 0), 6)
            other = other.reshape(h, w, 1) * tint[None, None, :]
        pixels = np.where(cover[:, :, None], other.astype(np.uint8), pixels)
    return pixels


def render_field_surface(seed: int, index: int, shots: list[FieldShot], *,
                         families: tuple[str, ...] = FAMILIES) -> tuple[dict, list[bytes]]:
    """The JPEG bytes of `shots` of surface `index` (its own bark: the same (seed, index) gives
    the same bark in every shot) and its manifest entry {index, seed, family, photos: [...]}."""
    family, relief, scene = surface_scene(seed, index, families, FIELD_MARGIN_CM)
    k = float(R_PX_PER_CM)
    lamps: dict = {}
    setup_rng = surface_rng(seed, index, 0)
    photos, entries = [], []
    lit: dict[Shot, np.ndarray] = {}  # a tripod light's radiance, shared by the shots under it
    for number, field in enumerate(shots):
        shot = field.shot
        shot_rng = surface_rng(seed, index, 1 + SHOT_CONDITIONS.index(shot.condition),
                               0 if shot.condition == "random" else LIGHTS.index(shot.light), shot.pose)
        radiance = lit.get(shot)
        if radiance is None:
            radiance = shot_radiance(shot, relief, k, scene, lamps, setup_rng, shot_rng)
            if shot.condition != "random":
                lit[shot] = radiance
        jitter = shot_rng.normal(0, 0.4, 2)
        homography, out = field_homography(field, relief.height.shape, jitter)
        scale = field.px_scale
        source, _ = optics_in_r(radiance, k / (NOMINAL_PHOTO_PX_PER_CM * scale / field.distance), scale, shot_rng)
        photo = cv2.warpPerspective(source, homography, out, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        photo = blur_photo(photo, field.defocus_px * scale, field.motion_px * scale, shot_rng)
        exposure = auto_exposure(radiance, radiance) * math.exp(shot_rng.normal(0, 0.04))
        pixels = sensor(photo, exposure * field.light, shot_rng)
        if field.light < 1:  # the phone's gain: brightness back, noise with it (the encoding is √)
            pixels = cv2.convertScaleAbs(pixels, alpha=1 / math.sqrt(field.light))
        pixels = hide_bark(pixels, field.occluded, field.out_of_frame, shot_rng)
        if field.roll_deg % 360:
            pixels = np.ascontiguousarray(np.rot90(pixels, k=(field.roll_deg // 90) % 4))
        photos.append(encode_jpeg(pixels, field.jpeg_quality))
        entries.append({"number": number, "shot": shot.name, "yaw_deg": field.yaw_deg, "pitch_deg": field.pitch_deg,
                        "roll_deg": field.roll_deg, "distance": field.distance, "defocus_px": field.defocus_px,
                        "motion_px": field.motion_px, "light": field.light, "jpeg_quality": field.jpeg_quality,
                        "occluded": field.occluded, "out_of_frame": field.out_of_frame, "px_scale": scale,
                        "size": [int(pixels.shape[1]), int(pixels.shape[0])]})
    return {"index": index, "seed": seed, "family": family, "photos": entries}, photos
