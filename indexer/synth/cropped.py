"""Cropped photos of one bark surface under chosen lights: the photos a registry holds.

A registry enrolls bark-window crops (what `barkid align` cuts out of a framed photo). To fill a
gallery of 10⁴–10⁵ such photos the frame is skipped: the surface's relief (window plus a margin)
is lit by a tripod lamp of a standard or harsh set-up (`lights.sample_lamps`) or by one random
light, then photographed straight into the crop through a hand-held pose (rotation, scale, a
little perspective), the optics and the sensor of `scene`. Every surface draws from its own
``SeedSequence(seed, spawn_key=(3, index))``: the same (seed, index) gives the same bark under
every light, and the same (seed, index, shots) the same bytes whatever the order of surfaces or
the number of workers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from indexer.core.imageio import encode_jpeg
from indexer.core.naming import FAMILIES
from indexer.synth.dataset import auto_exposure, pool_lamps, random_light_radiance
from indexer.synth.lights import LIGHT_SETUPS, LIGHTS, RANDOM_LIGHT, sample_lamps, sample_photo_light
from indexer.synth.relief import make_relief, sample_params
from indexer.synth.scene import (
    NOMINAL_PHOTO_PX_PER_CM,
    R_PX_PER_CM,
    WINDOW_CM,
    optics_in_r,
    sensor,
    shade,
    surface_shape,
)

MARGIN_CM = (3.0, 5.0)  # relief around the window (x, y) so that a turned pose still sees bark
SHOT_CONDITIONS = (*LIGHT_SETUPS, "random")


@dataclass(frozen=True)
class Shot:
    """One photo of a surface: condition standard / harsh (a tripod placement: front, left or
    right) or random (one random light, no flash), and the pose number (another hand-held pose)."""

    condition: str
    light: str = "front"
    pose: int = 0

    def __post_init__(self) -> None:
        if self.condition not in SHOT_CONDITIONS:
            raise ValueError(f"unknown condition {self.condition!r}; expected one of {', '.join(SHOT_CONDITIONS)}")
        if self.condition != "random" and self.light not in LIGHTS:
            raise ValueError(f"unknown light {self.light!r}; expected one of {', '.join(LIGHTS)}")

    @property
    def name(self) -> str:
        light = "random" if self.condition == "random" else f"{self.condition}-{self.light}"
        return f"{light}_{self.pose}"


def surface_rng(seed: int, index: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(3, index, *key)))


def crop_pose(rng: np.random.Generator, px_per_cm: float, source: tuple[int, int], scale: float
              ) -> tuple[np.ndarray, tuple[int, int]]:
    """A hand-held pose as a homography from the relief (source (H, W) px) into the crop:
    turned ±6°, the camera 0.85–1.18× as near, each corner pushed by up to 2 % of the crop (a
    slight perspective). -> (3, 3) homography, crop size (w, h)."""
    zoom = scale * float(rng.uniform(0.85, 1.18))
    out = (int(round(WINDOW_CM[0] * px_per_cm * zoom)), int(round(WINDOW_CM[1] * px_per_cm * zoom)))
    angle = math.radians(float(rng.uniform(-6.0, 6.0)))
    centre = np.array([(source[1] - 1) / 2, (source[0] - 1) / 2]) + rng.normal(0, 0.4 * px_per_cm, 2)
    half = np.array([WINDOW_CM[0], WINDOW_CM[1]]) * px_per_cm / 2
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * half
    rotation = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    source_quad = corners @ rotation.T + centre
    target = np.array([[0, 0], [out[0] - 1, 0], [out[0] - 1, out[1] - 1], [0, out[1] - 1]], np.float64)
    target += rng.uniform(-0.02, 0.02, (4, 2)) * np.array(out)
    homography = cv2.getPerspectiveTransform(source_quad.astype(np.float32), target.astype(np.float32))
    return homography, out


def shot_radiance(shot: Shot, relief, k: float, scene: dict, lamps: dict, setup_rng: np.random.Generator,
              shot_rng: np.random.Generator) -> np.ndarray:
    """Linear radiance (H, W, 3) of the relief under the shot's light."""
    y_cm = (np.arange(relief.height.shape[0], dtype=np.float32) + 0.5) / k - relief.height.shape[0] / k / 2
    radius = scene["trunk_radius_cm"]
    height = (relief.height - ((radius - np.sqrt(radius**2 - y_cm**2)) * k)[:, None]).astype(np.float32)
    if shot.condition in LIGHT_SETUPS:
        if shot.condition not in lamps:  # one set-up per surface and condition, as a tripod stays put
            lamps[shot.condition] = sample_lamps(setup_rng, scene, shot.condition)
        return shade(height, relief.albedo, relief.gloss, k, lamps[shot.condition][LIGHTS.index(shot.light)])
    shape = surface_shape(height, k)
    pool = pool_lamps(shot_rng, shape, k, RANDOM_LIGHT.lamps[1])
    light = sample_photo_light(shot_rng, len(pool.placements), flash_possible=False)
    radiance, _, _ = random_light_radiance(light, pool, shape, relief.albedo, relief.gloss, k,
                                           (slice(None), slice(None)))
    return radiance


def surface_scene(seed: int, index: int, families: tuple[str, ...], margin_cm: tuple[float, float]):
    """Surface `index`'s family, relief (the window plus `margin_cm` (x, y) on each side, at
    `R_PX_PER_CM`) and scene (trunk radius, lamp distance and colour), all drawn from its own
    generator: the same (seed, index, margin) gives the same bark."""
    rng = surface_rng(seed, index)
    family = families[int(rng.integers(len(families)))]
    params = sample_params(family, rng)
    k = float(R_PX_PER_CM)
    shape = (int(round((WINDOW_CM[1] + 2 * margin_cm[1]) * k)), int(round((WINDOW_CM[0] + 2 * margin_cm[0]) * k)))
    relief = make_relief(family, params, shape, k, rng)
    scene = {"trunk_radius_cm": float(rng.uniform(18.0, 40.0)), "lamp_distance_cm": float(rng.uniform(70, 110)),
             "lamp_colour": [float(v) for v in np.exp(rng.normal(0, 0.04, 3)) * [1.02, 1.0, 0.97]]}
    return family, relief, scene


def render_cropped_surface(seed: int, index: int, shots: list[Shot], *, families: tuple[str, ...] = FAMILIES,
                           quality: int = 92) -> tuple[dict, list[bytes]]:
    """The JPEG bytes of `shots` of surface `index` (its family drawn from `families`, its relief
    parameters, the relief scale among them, from `sample_params`) and its manifest entry."""
    family, relief, scene = surface_scene(seed, index, families, MARGIN_CM)
    k = float(R_PX_PER_CM)
    shape = relief.height.shape
    lamps: dict = {}
    setup_rng = surface_rng(seed, index, 0)
    photos, entries = [], []
    for shot in shots:
        shot_rng = surface_rng(seed, index, 1 + SHOT_CONDITIONS.index(shot.condition),
                               0 if shot.condition == "random" else LIGHTS.index(shot.light), shot.pose)
        radiance = shot_radiance(shot, relief, k, scene, lamps, setup_rng, shot_rng)
        homography, out = crop_pose(shot_rng, NOMINAL_PHOTO_PX_PER_CM, shape, 1.0)
        source, _ = optics_in_r(radiance, k / NOMINAL_PHOTO_PX_PER_CM, 1.0, shot_rng)
        photo = cv2.warpPerspective(source, homography, out, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        exposure = auto_exposure(radiance, radiance)
        pixels = sensor(photo, exposure * math.exp(shot_rng.normal(0, 0.04)), shot_rng)
        photos.append(encode_jpeg(pixels, quality))
        entries.append({"shot": shot.name, "condition": shot.condition, "light": shot.light, "pose": shot.pose,
                        "size": list(out)})
    return {"index": index, "seed": seed, "family": family, "photos": entries}, photos
