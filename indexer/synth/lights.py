"""The light of each photo (`barkid synth --light`): where the lamps stand, how bright and what
colour they are, the ambient fill, an on-camera flash and wet bark.

- ``standard`` and ``harsh``: three tripod placements per surface (front, left, right; `LIGHT_SETUPS`),
  one lamp each, four camera poses under each.
- ``random``: every photo its own light (`RandomLight`): 1–3 lamps, each 5–60° above the frame
  plane from any direction in it, a black-body colour of 2700–6500 K, 0–30 % ambient fill;
  sometimes an on-camera flash (frontal, a narrow beam) and sometimes wet bark (darker albedo,
  glossier, a sharper highlight). The tripod lamps of a surface's photos are drawn from a pool
  of placements shaded once per surface (`RANDOM_POOL`), so that shading costs a few lamps a
  surface rather than two a photo; the photos differ in which lamps, powers, colours, fill, flash
  and wetness.
- ``mixed``: per surface three slots of four poses (`MIXED_SLOTS`): one standard placement, one
  harsh placement, four random-light photos, so that the 12 photos of every Bark-Aligned tuple
  span strong changes of light.

Each photo's light goes into the manifest (`lamp_entry`): its condition (standard, harsh or
random), every lamp with its direction, distance, power, colour and beam, the ambient fill and
whether the bark was wet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from indexer.synth.scene import Lamp, above_plane_deg, direction_angles

LIGHTS = ("front", "left", "right")


@dataclass(frozen=True)
class LightSetup:
    """Where the three tripod placements of a surface go: azimuth around the trunk per light
    (± 3° jitter) and elevation along the trunk drawn uniformly in a range (degrees)."""

    azimuth_deg: dict
    elevation_deg: tuple[float, float]


# "standard": the lamp moved by ±35° around the trunk and raised 25–40°: strong but moderate
# changes (SIFT + LR keeps mAP ≈ 0.9 on it). "harsh": side light at ±65°, and every lamp (the
# front one too) at 10–25°, near grazing, so that ridges cast long shadows that swap sides
# between "left" and "right" — the regime where the thesis found hand-crafted descriptors failing
# (Table 3.4: SIFT + GV mAP 0.27).
LIGHT_SETUPS = {
    "standard": LightSetup({"front": 0.0, "left": -35.0, "right": 35.0}, (25.0, 40.0)),
    "harsh": LightSetup({"front": 0.0, "left": -65.0, "right": 65.0}, (10.0, 25.0)),
}
LIGHT_MODES = (*LIGHT_SETUPS, "random", "mixed")
MIXED_SLOTS = ("standard", "harsh", "random")  # one slot of POSES_PER_LIGHT photos each
RANDOM_POOL = {"random": 6, "mixed": 3}  # tripod placements shaded per surface
AMBIENT = 0.035  # the night's ambient irradiance under every light (shade's default)


@dataclass(frozen=True)
class RandomLight:
    """What `--light random` draws per photo (ranges uniform). Powers are relative (the camera's
    auto-exposure sets the brightness); the ambient fill is a share of the lamps' total power."""

    lamps: tuple[int, int] = (1, 3)
    above_plane_deg: tuple[float, float] = (5.0, 60.0)
    distance_cm: tuple[float, float] = (60.0, 140.0)
    power: tuple[float, float] = (0.25, 1.0)
    temperature_k: tuple[float, float] = (2700.0, 6500.0)
    ambient_fill: tuple[float, float] = (0.0, 0.3)
    flash_probability: float = 0.25
    flash_temperature_k: tuple[float, float] = (5000.0, 6500.0)
    flash_beam: tuple[float, float] = (15.0, 60.0)  # cos^beam: 0.5–0.07 at the frame's ends, 17° off axis
    wet_probability: float = 0.2
    wet_albedo: tuple[float, float] = (0.45, 0.7)  # albedo factor of wet bark
    wet_gloss: tuple[float, float] = (0.25, 0.6)  # added specular weight
    wet_specular_exponent: tuple[float, float] = (80.0, 200.0)


RANDOM_LIGHT = RandomLight()
DRY_SPECULAR_EXPONENT = 40.0  # shade's


@dataclass(frozen=True)
class PhotoLamp:
    """One lamp of a random-light photo: a pooled tripod placement (pool_index) or the flash
    (None), its relative power and colour temperature."""

    pool_index: int | None
    power: float
    temperature_k: float


@dataclass(frozen=True)
class RandomPhotoLight:
    """The light of one random-light photo. wet: (albedo factor, added gloss, specular exponent)
    of wet bark, or None when dry."""

    lamps: tuple[PhotoLamp, ...]
    ambient_fill: float
    flash_beam: float
    wet: tuple[float, float, float] | None

    def ambient(self) -> float:
        return AMBIENT + self.ambient_fill * sum(lamp.power for lamp in self.lamps)

    def specular_exponent(self) -> float:
        return self.wet[2] if self.wet else DRY_SPECULAR_EXPONENT


def sample_lamps(task_rng: np.random.Generator, scene: dict, light: str = "standard") -> list[Lamp]:
    """The three tripod placements of one surface under LIGHT_SETUPS[light] (standard: azimuth
    ≈ 0 / -35 / +35°, elevation 25–40°)."""
    setup = LIGHT_SETUPS[light]
    lamps = []
    for name in LIGHTS:
        lamps.append(Lamp(
            name=name,
            azimuth_deg=float(setup.azimuth_deg[name] + task_rng.normal(0, 3.0)),
            elevation_deg=float(task_rng.uniform(*setup.elevation_deg)),
            distance_cm=float(scene["lamp_distance_cm"] * math.exp(task_rng.normal(0, 0.08))),
            power=1.0,
            colour=tuple(scene["lamp_colour"]),
        ))
    return lamps


def sample_placements(rng: np.random.Generator, count: int) -> list[Lamp]:
    """`count` tripod placements of random light, unit power and white: each RANDOM_LIGHT
    above_plane_deg above the frame plane, from a direction in it drawn uniformly all round."""
    lamps = []
    for index in range(count):
        above = math.radians(float(rng.uniform(*RANDOM_LIGHT.above_plane_deg)))
        around = float(rng.uniform(0.0, 2.0 * math.pi))
        vector = np.array([math.cos(above) * math.cos(around), math.cos(above) * math.sin(around), math.sin(above)])
        azimuth, elevation = direction_angles(vector)
        lamps.append(Lamp(name=f"lamp-{index}", azimuth_deg=azimuth, elevation_deg=elevation,
                          distance_cm=float(rng.uniform(*RANDOM_LIGHT.distance_cm)), power=1.0, colour=(1.0, 1.0, 1.0)))
    return lamps


def sample_photo_light(rng: np.random.Generator, pool_size: int, flash_possible: bool = True) -> RandomPhotoLight:
    """The light of one random-light photo: 1–3 lamps (one the flash with RANDOM_LIGHT's
    probability, when the photo has a camera), the others distinct placements of the pool."""
    r = RANDOM_LIGHT
    count = int(rng.integers(r.lamps[0], r.lamps[1] + 1))
    flash = bool(flash_possible and rng.random() < r.flash_probability)
    lamps = []
    if flash:
        lamps.append(PhotoLamp(None, float(rng.uniform(*r.power)), float(rng.uniform(*r.flash_temperature_k))))
    for index in rng.choice(pool_size, size=min(count - flash, pool_size), replace=False):
        lamps.append(PhotoLamp(int(index), float(rng.uniform(*r.power)), float(rng.uniform(*r.temperature_k))))
    fill = float(rng.uniform(*r.ambient_fill))
    beam = float(rng.uniform(*r.flash_beam)) if flash else 0.0
    wet = None
    if rng.random() < r.wet_probability:
        wet = (float(rng.uniform(*r.wet_albedo)), float(rng.uniform(*r.wet_gloss)),
               float(rng.uniform(*r.wet_specular_exponent)))
    return RandomPhotoLight(lamps=tuple(lamps), ambient_fill=fill, flash_beam=beam, wet=wet)


def flash_lamp(camera_cm: np.ndarray, power: float, colour: tuple[float, float, float], beam: float) -> Lamp:
    """A flash at the camera (camera_cm (3,): its position in cm from the frame's centre, R's axes)
    pointing at the frame's centre."""
    azimuth, elevation = direction_angles(camera_cm)
    return Lamp(name="flash", azimuth_deg=azimuth, elevation_deg=elevation,
                distance_cm=float(np.linalg.norm(camera_cm)), power=power, colour=colour, beam=beam)


def lamp_entry(lamp: Lamp, kind: str, temperature_k: float | None = None) -> dict:
    """A lamp as the manifest lists it. kind: "tripod" or "flash"; temperature_k: None where the
    colour is the tree's lamp colour (standard, harsh)."""
    return {"kind": kind, "name": lamp.name, "azimuth_deg": lamp.azimuth_deg, "elevation_deg": lamp.elevation_deg,
            "above_plane_deg": above_plane_deg(lamp.azimuth_deg, lamp.elevation_deg),
            "distance_cm": lamp.distance_cm, "power": lamp.power, "colour": list(lamp.colour),
            "temperature_k": temperature_k, "beam": lamp.beam}


def light_entry(condition: str, lamps: list[dict], ambient_fill: float = 0.0,
                wet: tuple[float, float, float] | None = None) -> dict:
    """The light fields of one photo's manifest entry."""
    return {"light_condition": condition, "lamps": lamps, "ambient_fill": ambient_fill, "wet": wet is not None,
            "wet_bark": None if wet is None else {"albedo_factor": wet[0], "added_gloss": wet[1],
                                                  "specular_exponent": wet[2]}}
