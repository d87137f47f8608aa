"""`barkid synth`: render a Bark-Id-like dataset of lit bark photographed in the marker frame.

Per tree two distinct surfaces, per surface 12 photos: under standard or harsh light 3 lamp
placements (front, left, right) × 4 hand-held camera poses, under random light 12 photos each lit
its own way, under mixed light 4 standard, 4 harsh and 4 random (`lights`); plus framed-less,
already cropped distractor photos. The physics is in `relief` (height field, albedo) and `scene`
(frame, lamps, shadows, camera, sensor).

Every surface and distractor draws from its own `SeedSequence(seed, spawn_key=...)`, so the
output is byte-identical for a seed whatever the number of workers or their order.

`--generator` picks the renderer: `families` (the default: the bark families of `relief`, the
lights of `lights`) or `cellular`, the held-out generator that training never sees (`cellular`).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from indexer import MAX_IMAGE_PIXELS
from indexer.core.imageio import encode_jpeg, read_image, write_png
from indexer.core.naming import FAMILIES, surface_name, tree_name
from indexer.synth.lights import (
    LIGHT_MODES,
    LIGHT_SETUPS,
    LIGHTS,
    MIXED_SLOTS,
    RANDOM_LIGHT,
    RANDOM_POOL,
    RandomPhotoLight,
    flash_lamp,
    lamp_entry,
    light_entry,
    sample_lamps,
    sample_photo_light,
    sample_placements,
)
from indexer.synth.relief import make_relief, sample_params
from indexer.synth.scene import (
    MARKER_IDS,
    NOMINAL_PHOTO_PX_PER_CM,
    R_PX_PER_CM,
    WINDOW_CM,
    Background,
    Lamp,
    LampLight,
    Layout,
    Pose,
    SurfaceShape,
    build_reference,
    camera_position,
    lamp_light,
    light_background,
    make_background,
    optics_in_r,
    photo_scale,
    project,
    sample_pose,
    sensor,
    shade,
    shade_lamps,
    surface_shape,
    temperature_tint,
)

FORMAT = "barkid-synth/1"
# The families `barkid synth` renders unless --families says otherwise: Bark-Id's two.
DEFAULT_FAMILIES = ("elm", "redpine")
POSES_PER_LIGHT = 4
PHOTOS_PER_SURFACE = len(LIGHTS) * POSES_PER_LIGHT
GENERATORS = ("families", "cellular")  # the default generator, and the held-out one
HELD_OUT_GENERATORS = ("cellular",)
SURFACES_PER_TREE = 2
MIN_SIZE = (320, 240)


@dataclass(frozen=True)
class SynthConf:
    """What to render. size = (width, height) of the framed photos in pixels."""

    trees: int = 10
    seed: int = 0
    distractors: int = 0
    size: tuple[int, int] = (1600, 1200)
    families: tuple[str, ...] = DEFAULT_FAMILIES
    workers: int = 1
    preview: bool = False
    progress: bool = True
    light: str = "standard"
    generator: str = "families"

    def __post_init__(self) -> None:
        object.__setattr__(self, "size", tuple(int(v) for v in self.size))
        object.__setattr__(self, "families", tuple(self.families))
        if self.trees < 1:
            raise ValueError(f"--trees must be at least 1 (got {self.trees})")
        if self.distractors < 0:
            raise ValueError(f"--distractors must be 0 or more (got {self.distractors})")
        if self.seed < 0:
            raise ValueError(f"--seed must be 0 or more (got {self.seed})")
        if self.workers < 1:
            raise ValueError(f"--workers must be at least 1 (got {self.workers})")
        if len(self.size) != 2 or self.size[0] < MIN_SIZE[0] or self.size[1] < MIN_SIZE[1]:
            raise ValueError(f"--size must be at least {MIN_SIZE[0]}x{MIN_SIZE[1]} (got {self.size})")
        if self.size[0] * self.size[1] > MAX_IMAGE_PIXELS:
            raise ValueError(f"--size {self.size[0]}x{self.size[1]} has more than {MAX_IMAGE_PIXELS:,} pixels")
        if self.light not in LIGHT_MODES:
            raise ValueError(f"unknown --light {self.light!r}; expected one of {', '.join(LIGHT_MODES)}")
        if self.generator not in GENERATORS:
            raise ValueError(f"unknown --generator {self.generator!r}; expected one of {', '.join(GENERATORS)}")
        if self.generator != "families" and (self.light != "standard" or self.distractors):
            raise ValueError(f"--generator {self.generator} draws its own lights and renders no distractors; "
                             "--light and --distractors are the families generator's")
        if not self.families:
            raise ValueError("--families must name at least one family")
        unknown = [f for f in self.families if f not in FAMILIES]
        if unknown:
            raise ValueError(f"unknown bark family {unknown[0]!r}; expected some of {', '.join(FAMILIES)}")
        if len(set(self.families)) != len(self.families):
            raise ValueError(f"--families lists a family twice: {','.join(self.families)}")

    @property
    def px_per_cm(self) -> float:
        """Resolution of R: 20 px/cm at 1600 × 1200 (a bit above the photo at scale 1.4)."""
        return float(max(4, round(R_PX_PER_CM * photo_scale(self.size))))


@dataclass(frozen=True)
class SurfaceTask:
    conf: SynthConf
    index: int  # global surface number, seeds the surface
    tree_index: int  # global tree number, seeds what both sides of a tree share
    surface_id: str
    tree_id: str
    family: str
    out: Path


@dataclass(frozen=True)
class DistractorTask:
    conf: SynthConf
    index: int
    out: Path


@dataclass
class Plan:
    surfaces: list[SurfaceTask] = field(default_factory=list)
    distractors: list[DistractorTask] = field(default_factory=list)


def make_plan(conf: SynthConf, out: Path) -> Plan:
    """Name every tree and surface: trees take the families in turn, numbered per family from 1."""
    plan = Plan()
    from indexer.synth import cellular

    families = conf.families if conf.generator == "families" else (cellular.FAMILY,)
    counters = {family: 0 for family in families}
    for tree_index in range(conf.trees):
        family = families[tree_index % len(families)]
        counters[family] += 1
        if conf.generator == "families":
            tree_id = tree_name(family, counters[family])
        else:
            tree_id = f"{cellular.CODE}-tree-{counters[family]}"
        for frame in range(1, SURFACES_PER_TREE + 1):
            plan.surfaces.append(SurfaceTask(conf, len(plan.surfaces), tree_index, surface_name(tree_id, frame),
                                             tree_id, family, out))
    plan.distractors = [DistractorTask(conf, i, out) for i in range(conf.distractors)]
    return plan


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


def _rounded(value):
    """Floats to 10 significant digits (homography entries span 1e-5..1e3) for a readable manifest."""
    if isinstance(value, float):
        return float(f"{value:.10g}")
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_rounded(v) for v in value]
    if isinstance(value, np.ndarray):
        return _rounded(value.tolist())
    if isinstance(value, np.generic):
        return _rounded(value.item())
    return value


def surface_params(task: SurfaceTask) -> tuple[dict, dict]:
    """Relief parameters of a surface (its tree's, each value jittered) and tree-level scene
    parameters (trunk radius, frame thickness, lamp colour)."""
    tree_rng = _rng(task.conf.seed, 1, task.tree_index)
    tree = sample_params(task.family, tree_rng)
    scene = {
        "trunk_radius_cm": float(tree_rng.uniform(18.0, 40.0)),
        "frame_top_cm": float(tree_rng.uniform(1.0, 1.6)),
        "lamp_colour": [float(v) for v in np.exp(tree_rng.normal(0, 0.04, 3)) * [1.02, 1.0, 0.97]],
        "lamp_distance_cm": float(tree_rng.uniform(70.0, 110.0)),
    }
    rng = _rng(task.conf.seed, 0, task.index, 0)
    jitter = {key: float(value * math.exp(rng.normal(0, 0.12))) if key not in ("tint",) else float(value + rng.normal(0, 0.2))
              for key, value in tree.items()}
    jitter["lichen"] = min(jitter["lichen"], 0.4)
    jitter["moss"] = min(jitter["moss"], 0.35)
    jitter["wet"] = min(jitter["wet"], 0.45)
    return jitter, scene


def auto_exposure(radiance: np.ndarray, bark: np.ndarray) -> float:
    """Exposure that puts the median bark at mid-grey without clipping the white fabric much.
    radiance (H, W, 3) of R, bark (h, w, 3) its bark window."""
    median_bark = float(np.median(bark[::3, ::3, 1]))
    bright = float(np.quantile(radiance[::3, ::3, 1], 0.995))
    return min(0.14 / max(median_bark, 1e-4), 0.97 / max(bright, 1e-4))


@dataclass
class PooledLamps:
    """The tripod placements that one surface's random-light photos share (unit power, white),
    each with its light on R (`LampLight`) and on the background (Hb, Wb, 3), computed once."""

    placements: list[Lamp]
    lights: list[LampLight]
    backgrounds: list[np.ndarray | None]


def pool_lamps(rng: np.random.Generator, shape: SurfaceShape, px_per_cm: float, count: int,
               background: Background | None = None) -> PooledLamps:
    placements = sample_placements(rng, count)
    return PooledLamps(placements=placements, lights=[lamp_light(shape, px_per_cm, lamp) for lamp in placements],
                       backgrounds=[None if background is None else light_background(background, lamp)
                                    for lamp in placements])


def random_light_radiance(light: RandomPhotoLight, pool: PooledLamps, shape: SurfaceShape, albedo: np.ndarray,
                          gloss: np.ndarray, px_per_cm: float, wet_region: tuple[slice, slice],
                          camera_cm: np.ndarray | None = None, background: Background | None = None,
                          ) -> tuple[np.ndarray, np.ndarray | None, list[dict]]:
    """Radiance of R (H, W, 3) under one random-light photo's lamps (pooled placements scaled by
    power and colour temperature, the flash at `camera_cm` shaded here), its background (Hb, Wb,
    3) or None, and the manifest entries of its lamps. Wet bark darkens and glosses `wet_region`."""
    lights, entries, behind = [], [], None
    for lamp in light.lamps:
        colour = temperature_tint(lamp.temperature_k)
        if lamp.pool_index is None:
            placed = flash_lamp(camera_cm, lamp.power, colour, light.flash_beam)
            lights.append((lamp_light(shape, px_per_cm, placed), np.ones(3, np.float32)))
            lamp_behind = None if background is None else light_background(background, placed)
            entries.append(lamp_entry(placed, "flash", lamp.temperature_k))
        else:
            placed = replace(pool.placements[lamp.pool_index], power=lamp.power, colour=colour)
            weight = np.float32(lamp.power) * np.asarray(colour, np.float32)
            lights.append((pool.lights[lamp.pool_index], weight))
            pooled = pool.backgrounds[lamp.pool_index]
            lamp_behind = None if pooled is None else cv2.multiply(pooled, tuple(float(w) for w in weight) + (0.0,))
            entries.append(lamp_entry(placed, "tripod", lamp.temperature_k))
        if lamp_behind is not None:
            behind = lamp_behind if behind is None else cv2.add(behind, lamp_behind)
    if light.wet is not None:
        factor, added_gloss, _ = light.wet
        albedo, gloss = albedo.copy(), gloss.copy()
        albedo[wet_region] *= np.float32(factor)
        gloss[wet_region] += np.float32(added_gloss)
    radiance = shade_lamps(shape, albedo, gloss, lights, light.ambient(), light.specular_exponent())
    return radiance, behind, entries


class SurfaceCamera:
    """What every photo of one surface shares — the reference render (height, albedo, gloss on
    the layout's R grid), the background, the random stream, the output folder — and the photos
    taken so far (their manifest entries, in order). A generator with another camera overrides
    `optics`, `sensor` and `jpeg_quality` (`cellular.CellularCamera`)."""

    optics = staticmethod(optics_in_r)
    sensor = staticmethod(sensor)
    jpeg_quality = (86, 96)  # drawn in [low, high)

    def __init__(self, task: SurfaceTask, layout: Layout, height: np.ndarray, albedo: np.ndarray, gloss: np.ndarray,
                 background, rng: np.random.Generator) -> None:
        self.task, self.layout, self.rng, self.background = task, layout, rng, background
        self.height, self.albedo, self.gloss = height, albedo, gloss
        self.k = layout.px_per_cm
        self.rows, self.cols = layout.window_slices()
        self.ones = np.ones(height.shape, np.float32)
        self.size = task.conf.size
        self.centres_r = layout.marker_centres()
        self.folder = task.out / task.surface_id
        self.folder.mkdir(parents=True, exist_ok=True)
        self.images: list[dict] = []

    def photograph(self, radiance: np.ndarray, behind_r: np.ndarray, exposure: float, pose: Pose,
                   homography: np.ndarray, light_name: str, pose_index: int, first_lamp: dict,
                   light_fields: dict) -> None:
        """Optics, warp into the photo, background, sensor, JPEG; appends the photo's manifest entry."""
        size, rng, surface_id = self.size, self.rng, self.task.surface_id
        ratio = self.k / (NOMINAL_PHOTO_PX_PER_CM * photo_scale(size) * pose.scale)
        source, _ = self.optics(radiance, ratio, photo_scale(size), rng)
        bark = cv2.warpPerspective(source, homography, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        alpha = cv2.warpPerspective(self.ones, homography, size, flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT)
        behind = cv2.warpPerspective(behind_r, homography @ self.background.to_r, size, flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REFLECT_101)
        photo = cv2.blendLinear(bark, behind, alpha, cv2.subtract(1.0, alpha))
        pixels = self.sensor(photo, exposure * math.exp(rng.normal(0, 0.04)), rng)
        quality = int(rng.integers(*self.jpeg_quality))
        name = f"{surface_id}_{light_name}_{pose_index}.jpg"
        (self.folder / name).write_bytes(encode_jpeg(pixels, quality))
        self.images.append({
            "file": f"{surface_id}/{name}",
            "light": light_name,
            "light_azimuth_deg": first_lamp["azimuth_deg"],
            "light_elevation_deg": first_lamp["elevation_deg"],
            "pose": pose_index,
            "H_R_to_image": homography,
            "marker_centres": project(self.centres_r, homography),
            **light_fields,
        })

    def tripod_photos(self, lamp: Lamp, condition: str, light_name: str, count: int) -> None:
        """`count` poses under one tripod placement of a standard or harsh set-up."""
        radiance = shade(self.height, self.albedo, self.gloss, self.k, lamp)
        exposure = auto_exposure(radiance, radiance[self.rows, self.cols])
        behind_r = light_background(self.background, lamp)
        entry = lamp_entry(lamp, "tripod")
        fields = light_entry(condition, [entry])
        for pose_index in range(count):
            pose, homography = sample_pose(self.layout, self.size, self.rng)
            self.photograph(radiance, behind_r, exposure, pose, homography, light_name, pose_index, entry, fields)

    def random_light_photos(self, light_kind: str, scene: dict) -> None:
        """The photos of a random or mixed light: each under its own draw from a pool of lamp
        placements, or (mixed) some slots under a tripod set-up."""
        rng, k = self.rng, self.k
        shape = surface_shape(self.height, k)
        pool = pool_lamps(rng, shape, k, RANDOM_POOL[light_kind], self.background)
        slots = [("random", PHOTOS_PER_SURFACE)] if light_kind == "random" else [
            (slot, POSES_PER_LIGHT) for slot in MIXED_SLOTS]
        for condition, count in slots:
            if condition in LIGHT_SETUPS:
                placements = sample_lamps(rng, scene, condition)
                self.tripod_photos(placements[int(rng.integers(len(placements)))], condition, condition, count)
                continue
            for pose_index in range(count):
                pose, homography = sample_pose(self.layout, self.size, rng)
                light = sample_photo_light(rng, len(pool.placements))
                radiance, behind_r, lamps = random_light_radiance(
                    light, pool, shape, self.albedo, self.gloss, k, (self.rows, self.cols),
                    camera_position(self.layout, pose, self.size), self.background)
                exposure = auto_exposure(radiance, radiance[self.rows, self.cols])
                fields = light_entry("random", lamps, light.ambient_fill, light.wet)
                self.photograph(radiance, behind_r, exposure, pose, homography, condition, pose_index, lamps[0],
                                fields)


def render_surface(task: SurfaceTask) -> dict:
    """Render and write the 12 photos of one surface. Returns its manifest entry."""
    conf = task.conf
    params, scene = surface_params(task)
    rng = _rng(conf.seed, 0, task.index, 1)
    layout = Layout(conf.px_per_cm)
    k = layout.px_per_cm
    rows, cols = layout.window_slices()
    relief = make_relief(task.family, params, (rows.stop - rows.start, cols.stop - cols.start), k, rng)
    height, albedo, gloss = build_reference(layout, relief, scene["trunk_radius_cm"], scene["frame_top_cm"], rng)
    albedo_mean = relief.albedo.reshape(-1, 3).mean(axis=0)
    background = make_background(layout, albedo_mean, scene["trunk_radius_cm"], rng)
    camera = SurfaceCamera(task, layout, height, albedo, gloss, background, rng)
    if conf.light in LIGHT_SETUPS:
        for lamp in sample_lamps(rng, scene, conf.light):
            camera.tripod_photos(lamp, conf.light, lamp.name, POSES_PER_LIGHT)
    else:
        camera.random_light_photos(conf.light, scene)
    return _rounded({
        "surface_id": task.surface_id,
        "tree_id": task.tree_id,
        "family": task.family,
        "params": {**params, **scene},
        "images": camera.images,
    })


def render_distractor(task: DistractorTask) -> dict:
    """Render and write one distractor: bark without frame, already cropped to about the size of
    a bark-window crop, under one of the three lamp placements."""
    conf = task.conf
    rng = _rng(conf.seed, 2, task.index)
    family = conf.families[int(rng.integers(len(conf.families)))]
    params = sample_params(family, rng)
    k = conf.px_per_cm
    margin_x, margin_y = 3.0, 5.0
    shape = (int(round((WINDOW_CM[1] + 2 * margin_y) * k)), int(round((WINDOW_CM[0] + 2 * margin_x) * k)))
    relief = make_relief(family, params, shape, k, rng)
    scene = {"trunk_radius_cm": 30.0, "lamp_distance_cm": float(rng.uniform(70, 110)),
             "lamp_colour": [1.02, 1.0, 0.97]}
    condition = conf.light
    if conf.light == "mixed":
        condition = MIXED_SLOTS[task.index % len(MIXED_SLOTS)]
    y_cm = (np.arange(shape[0], dtype=np.float32) + 0.5) / k - shape[0] / k / 2
    sag = scene["trunk_radius_cm"] - np.sqrt(scene["trunk_radius_cm"] ** 2 - y_cm**2)
    if condition in LIGHT_SETUPS:
        lamp = sample_lamps(rng, scene, condition)[task.index % len(LIGHTS)]
        height = relief.height - (sag * k)[:, None]
        radiance = shade(height.astype(np.float32), relief.albedo, relief.gloss, k, lamp)
    else:  # random light without a camera frame to put a flash on
        height = (relief.height - (sag * k)[:, None]).astype(np.float32)
        shape_r = surface_shape(height, k)
        pool = pool_lamps(rng, shape_r, k, RANDOM_LIGHT.lamps[1])
        light = sample_photo_light(rng, len(pool.placements), flash_possible=False)
        whole = (slice(None), slice(None))
        radiance, _, _ = random_light_radiance(light, pool, shape_r, relief.albedo, relief.gloss, k, whole)
    exposure = auto_exposure(radiance, radiance)
    scale = NOMINAL_PHOTO_PX_PER_CM * photo_scale(conf.size) * float(rng.uniform(0.8, 1.25)) / k
    out_size = (int(round(WINDOW_CM[0] * k * scale)), int(round(WINDOW_CM[1] * k * scale)))
    angle = float(rng.uniform(-6, 6))
    affine = cv2.getRotationMatrix2D(((shape[1] - 1) / 2, (shape[0] - 1) / 2), angle, scale)
    affine[:, 2] += np.array([(out_size[0] - 1) / 2, (out_size[1] - 1) / 2]) - np.array([(shape[1] - 1) / 2, (shape[0] - 1) / 2])
    source, _ = optics_in_r(radiance, 1 / scale, photo_scale(conf.size), rng)
    photo = cv2.warpAffine(source, affine, out_size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    pixels = sensor(photo, exposure * math.exp(rng.normal(0, 0.04)), rng)
    name = f"distractor_{task.index:04d}.jpg"
    folder = task.out / "distractors"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_bytes(encode_jpeg(pixels, int(rng.integers(86, 96))))
    return {"file": f"distractors/{name}", "family": family, "light_condition": condition}


def _run(task: SurfaceTask | DistractorTask) -> tuple[str, int, dict]:
    if isinstance(task, SurfaceTask) and task.conf.generator == "cellular":
        from indexer.synth.cellular import render_cellular_surface

        return "surface", task.index, render_cellular_surface(task)
    if isinstance(task, SurfaceTask):
        return "surface", task.index, render_surface(task)
    return "distractor", task.index, render_distractor(task)


def contact_sheet(dataset: Path, surface: dict, thumb_width: int = 400) -> np.ndarray:
    """One surface's 12 photos as a grid in the order they were taken, four a row (standard and
    harsh: rows = lamp placements, columns = poses). -> (H, W, 3) uint8."""
    images = surface["images"]
    thumbs = []
    for image in images:
        photo = read_image(dataset / image["file"])
        h = int(round(photo.shape[0] * thumb_width / photo.shape[1]))
        thumb = cv2.resize(photo, (thumb_width, h), interpolation=cv2.INTER_AREA)
        label = f"{image['light']} {image['pose']}"
        cv2.putText(thumb, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
        thumbs.append(cv2.copyMakeBorder(thumb, 2, 2, 2, 2, cv2.BORDER_CONSTANT, value=(40, 40, 40)))
    rows = [np.hstack(thumbs[i:i + POSES_PER_LIGHT]) for i in range(0, len(thumbs), POSES_PER_LIGHT)]
    sheet = np.vstack(rows)
    title = np.full((40, sheet.shape[1], 3), 30, np.uint8)
    conditions = "/".join(dict.fromkeys(im.get("light_condition", "standard") for im in images))
    cv2.putText(title, f"{surface['surface_id']} ({surface['family']}, {conditions} light): "
                f"{len(rows)} lights x {POSES_PER_LIGHT} poses", (10, 28),
                cv2.FONT_HERSHEY_SIMPLEX, 0.8, (230, 230, 230), 2, cv2.LINE_AA)
    return np.vstack([title, sheet])


def reference_frame_entry(conf: SynthConf) -> dict:
    layout = Layout(conf.px_per_cm)
    return {
        "width": layout.width, "height": layout.height, "px_per_cm": layout.px_per_cm,
        "marker_ids": list(MARKER_IDS),
        "marker_centres": layout.marker_centres(),
        "bark_window": layout.window_corners(),
    }


def check_output(out: Path) -> None:
    """Refuse an OUT that cannot be created or already holds something; creates nothing."""
    if out.exists():
        if not out.is_dir():
            raise ValueError(f"OUT {out} exists and is not a directory")
        if any(out.iterdir()):
            raise ValueError(f"OUT {out} already exists and is not empty; choose a new directory")
        if not os.access(out, os.W_OK | os.X_OK):
            raise ValueError(f"OUT {out} is not writable")
        return
    parent = out.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"cannot create OUT {out}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"cannot create OUT {out}: {parent} is not writable")


def main(conf: SynthConf, out: Path) -> Path:
    """Render the dataset into `out` (created; must not exist or be empty). Returns `out`."""
    out = Path(out)
    check_output(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ValueError(f"cannot create OUT {out}: {error.strerror}") from None
    plan = make_plan(conf, out)
    tasks: list[SurfaceTask | DistractorTask] = [*plan.surfaces, *plan.distractors]
    surfaces: list[dict | None] = [None] * len(plan.surfaces)
    distractors: list[dict | None] = [None] * len(plan.distractors)
    total = len(plan.surfaces) * PHOTOS_PER_SURFACE + len(plan.distractors)
    with tqdm(total=total, unit="photo", desc="synth", disable=not conf.progress) as bar:
        def collect(result: tuple[str, int, dict]) -> None:
            kind, index, entry = result
            if kind == "surface":
                surfaces[index] = entry
                bar.update(len(entry["images"]))
            else:
                distractors[index] = entry
                bar.update(1)

        if conf.workers == 1 or len(tasks) == 1:
            threads = cv2.getNumThreads()
            cv2.setNumThreads(1)  # one core per worker, here too; the caller's setting comes back
            try:
                for task in tasks:
                    collect(_run(task))
            finally:
                cv2.setNumThreads(threads)
        else:
            with multiprocessing.get_context("spawn").Pool(min(conf.workers, len(tasks)), initializer=cv2.setNumThreads,
                                                          initargs=(1,)) as pool:
                for result in pool.imap_unordered(_run, tasks):
                    collect(result)
    manifest = {
        "format": FORMAT,
        "seed": conf.seed,
        "generator": conf.generator,
        "held_out": conf.generator in HELD_OUT_GENERATORS,
        "light": conf.light if conf.generator == "families" else conf.generator,
        "image_size": list(conf.size),
        "reference_frame": _rounded(reference_frame_entry(conf)),
        "surfaces": surfaces,
        "distractors": distractors,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    if conf.preview:
        write_png(out / "preview.png", contact_sheet(out, surfaces[0]))
    return out


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must look like 1600x1200 (got {text!r})") from None


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="barkid synth", description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="output directory (must not exist, or be empty)")
    parser.add_argument("--trees", type=int, required=True, help="number of trees (2 surfaces each, 12 photos per surface)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--distractors", type=int, default=0, help="number of unframed, cropped distractor photos")
    parser.add_argument("--size", type=parse_size, default=(1600, 1200), help="photo size WxH (default 1600x1200)")
    parser.add_argument("--families", default=",".join(DEFAULT_FAMILIES),
                        help=f"comma-separated bark families, of {', '.join(FAMILIES)} "
                        f"(default {','.join(DEFAULT_FAMILIES)})")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--light", choices=LIGHT_MODES, default="standard",
                        help="standard (lamp at ±35°, raised 25–40°), harsh (±65°, 10–25°, near grazing), "
                        "random (per photo 1–3 lamps 5–60° above the frame, 2700–6500 K, ambient fill, "
                        "sometimes a flash or wet bark) or mixed (per surface 4 standard, 4 harsh, 4 random)")
    parser.add_argument("--generator", choices=GENERATORS, default="families",
                        help="families (default: the bark families and lights above) or cellular, the held-out "
                        "generator (Worley cracks, Oren-Nayar + GGX, low grazing suns, a Bayer "
                        "sensor; no --light, --families or --distractors; never to train on)")
    parser.add_argument("--preview", action="store_true", help="also write OUT/preview.png, a contact sheet of one surface")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        conf = SynthConf(trees=args.trees, seed=args.seed, distractors=args.distractors, size=args.size,
                         families=tuple(f.strip() for f in args.families.split(",") if f.strip()),
                         workers=args.workers, preview=args.preview, progress=not args.quiet, light=args.light,
                         generator=args.generator)
        out = main(conf, args.out)
    except ValueError as error:
        print(f"barkid synth: error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {out / 'manifest.json'}")
    return 0
