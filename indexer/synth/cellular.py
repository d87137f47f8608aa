"""The held-out bark generator, `barkid synth --generator cellular`: bark that training never
sees, different from the default generator in every part that makes a photo.

- Relief: Worley (cellular) noise — F2 − F1 of feature points on a jittered grid under a
  Minkowski metric of exponent 1.3–3 (round to square cells), two octaves of cracks, each cell
  raised as a pillow at its own level — with a spectral (random-phase Fourier, 1/f^β) grain
  instead of the default generator's value noise and Voronoi labels.
- Reflectance: Oren–Nayar rough diffuse and a GGX (Trowbridge–Reitz) specular lobe with Schlick
  Fresnel, instead of Lambert and Blinn–Phong; albedo per cell from a palette of greys and
  browns, pale cork on the crack walls, crustose lichen dots.
- Lights (`cellular/2`): per surface three slots, each a low grazing sun 10–30° above the frame
  plane from an azimuth drawn per slot (anywhere), 2,800–6,000 K, with a weak blue sky dome
  (2–10 % of the sun's power) shaded by cavity occlusion and the normal's agreement with the
  dome's bright side, so the relief casts hard shadows that fall a different way in each slot;
  each slot's exposure is the auto exposure × 2^U(−1, 1). The default generator's lights
  (`lights`) are lamps on tripods in front of the trunk; these are a sun near the horizon.
- Camera: a defocus disc (pillbox) PSF instead of a Gaussian, then a sensor with an RGGB Bayer
  mosaic, Poisson–Gaussian noise in electrons (full well 1,500–6,000 e⁻, read noise 2–8 e⁻),
  12-bit raw, OpenCV demosaicing, cos⁴-like vignetting of random strength, the sRGB curve, an
  unsharp mask and JPEG quality 60–90.

The frame, its four ArUco markers, the trunk's curvature, the background and the hand-held poses
are the default generator's (`scene`), so that `barkid align` and `barkid eval` read its forests
unchanged. Its forests' manifests say `"generator": "cellular"` and `"held_out": true`
(`models.held_out` refuses them to training, vocabularies and calibration).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from indexer.synth.lights import lamp_entry, light_entry
from indexer.synth.relief import BarkRelief, smoothstep
from indexer.synth.scene import (
    Lamp,
    Layout,
    SurfaceShape,
    build_reference,
    lamp_light,
    light_background,
    light_vector,
    make_background,
    sample_pose,
    surface_shape,
    temperature_tint,
)

GENERATOR = "cellular"
FAMILY = "cellular"
CODE = "CW"  # its trees' Bark-Id code (CW-tree-1): a family of its own (indexer.core.naming)
GENERATOR_VERSION = "cellular/2"  # 2: low grazing suns (1: sun + sky, softbox, overcast)
LIGHT_SLOTS = ("graze1", "graze2", "graze3")
SUN_DISTANCE_CM = 10_000.0
SUN_ELEVATION_DEG = (10.0, 30.0)  # above the frame plane; the azimuth is anywhere
SKY_FILL = (0.02, 0.1)  # the sky's share of the sun's power: hard shadows
EXPOSURE_STOPS = 1.0  # each slot's exposure is the auto exposure × 2^U(−stops, stops)


# ------------------------------------------------------------------------------------- relief

def spectral_noise(rng: np.random.Generator, shape: tuple[int, int], wavelength_x: float, wavelength_y: float,
                   beta: float = 2.0) -> np.ndarray:
    """Random-phase Fourier noise: white noise filtered to a 1/f^β spectrum above the cut-off
    wavelengths (pixels along x and y). -> (H, W) float32, mean 0, std 1."""
    h, w = shape
    fy = np.fft.fftfreq(h)[:, None] * wavelength_y
    fx = np.fft.rfftfreq(w)[None, :] * wavelength_x
    radius = np.sqrt(fx * fx + fy * fy)
    amplitude = 1.0 / (1.0 + radius ** 2) ** (beta / 2.0)
    amplitude[0, 0] = 0.0
    spectrum = np.fft.rfft2(rng.standard_normal(shape).astype(np.float32)) * amplitude
    field = np.fft.irfft2(spectrum, s=shape).astype(np.float32)
    return (field - field.mean()) / (float(field.std()) + 1e-6)


def worley(rng: np.random.Generator, shape: tuple[int, int], cell_x: float, cell_y: float, exponent: float,
           warp_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Worley noise: distances (in cell units, Minkowski `exponent`) to the nearest and second
    nearest feature points of a jittered grid of cells about cell_x × cell_y pixels, the domain
    warped by up to `warp_px` pixels. -> F1, F2 (H, W) float32 and the nearest cell's id (H, W) int64."""
    h, w = shape
    wx = warp_px * spectral_noise(rng, shape, 2 * cell_x, 2 * cell_x)
    wy = warp_px * spectral_noise(rng, shape, 2 * cell_y, 2 * cell_y)
    u = (np.arange(w, dtype=np.float32)[None, :] + wx) / np.float32(cell_x)
    v = (np.arange(h, dtype=np.float32)[:, None] + wy) / np.float32(cell_y)
    nu, nv = int(w / cell_x) + 6, int(h / cell_y) + 6
    points = rng.uniform(0.05, 0.95, (nv, nu, 2)).astype(np.float32)
    cu, cv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    f1 = np.full(shape, np.inf, np.float32)
    f2 = np.full(shape, np.inf, np.float32)
    nearest = np.zeros(shape, np.int64)
    for dj in (-1, 0, 1):
        for di in (-1, 0, 1):
            gu, gv = np.clip(cu + di, -2, nu - 3), np.clip(cv + dj, -2, nv - 3)
            feature = points[gv + 2, gu + 2]
            du = np.abs(u - (gu + feature[..., 0]))
            dv = np.abs(v - (gv + feature[..., 1]))
            d = (du ** exponent + dv ** exponent) ** (1.0 / exponent)
            closer = d < f1
            f2 = np.where(closer, f1, np.minimum(f2, d))
            nearest = np.where(closer, (gv + 2) * nu + gu + 2, nearest)
            f1 = np.where(closer, d, f1)
    return f1, f2, nearest


def sample_params(rng: np.random.Generator) -> dict:
    """Random relief and reflectance parameters of one cellular surface (cm, fractions)."""
    u = rng.uniform
    return {
        "cell_length_cm": u(2.0, 5.5), "cell_aspect": u(0.7, 1.6), "metric_exponent": u(1.3, 3.0),
        "crack_depth_cm": u(0.6, 1.6), "crack_width": u(0.06, 0.16), "pillow_cm": u(0.15, 0.5),
        "fine_cracks": u(0.15, 0.5), "level_cm": u(0.1, 0.4), "warp": u(0.1, 0.35), "grain_cm": u(0.02, 0.08),
        "grain_beta": u(1.5, 2.6), "hue": u(0.0, 1.0), "value": u(0.6, 1.4), "cork": u(0.0, 1.0),
        "lichen": u(0.0, 0.25), "roughness": u(0.25, 0.6), "specular": u(0.2, 0.8),
        "trunk_radius_cm": u(16.0, 45.0), "frame_top_cm": u(1.0, 1.6),
    }


def make_cellular_relief(p: dict, shape: tuple[int, int], k: float, rng: np.random.Generator) -> BarkRelief:
    """The height field and albedo of one cellular surface on an (H, W) grid of R pixels (k px per
    cm); `gloss` holds the specular weight of the GGX lobe."""
    length = p["cell_length_cm"] * k
    width = length / p["cell_aspect"]
    f1, f2, cells = worley(rng, shape, length, width, p["metric_exponent"], p["warp"] * length)
    g1, g2, _ = worley(rng, shape, 0.4 * length, 0.4 * width, 2.0, 0.15 * length)
    crack = 1.0 - smoothstep((f2 - f1) / p["crack_width"])
    fine = 1.0 - smoothstep((g2 - g1) / (0.7 * p["crack_width"]))
    top = 1.0 - crack
    n_cells = int(cells.max()) + 1
    level = rng.uniform(-1.0, 1.0, n_cells).astype(np.float32)[cells]
    height = -p["crack_depth_cm"] * crack ** 1.5
    height += p["pillow_cm"] * np.clip(1.0 - 1.6 * f1, 0.0, 1.0) ** 0.7 * top
    height += p["level_cm"] * level * top
    height -= p["fine_cracks"] * p["crack_depth_cm"] * 0.35 * fine * top
    height += p["grain_cm"] * spectral_noise(rng, shape, 0.4 * k, 0.15 * k, p["grain_beta"])
    # Colour: a grey-to-brown palette per cell, pale cork on the crack walls, dark crack floors.
    brown = np.array([0.06, 0.10, 0.16], np.float32)
    grey = np.array([0.15, 0.16, 0.17], np.float32)
    tone = np.clip(p["hue"] + 0.25 * rng.standard_normal(n_cells).astype(np.float32), 0, 1)[cells][..., None]
    cell_colour = (tone * grey + (1 - tone) * brown) * np.float32(p["value"])
    cell_colour *= (0.75 + 0.5 * rng.uniform(0, 1, n_cells).astype(np.float32))[cells][..., None]
    cork = np.array([0.16, 0.26, 0.38], np.float32)
    wall = (np.clip(crack * (1 - crack) * 4.0, 0, 1) * p["cork"])[..., None]
    floor = np.array([0.02, 0.025, 0.035], np.float32)
    albedo = cell_colour + wall * (cork - cell_colour)
    albedo += (crack ** 3)[..., None] * (floor - albedo)
    albedo *= np.exp(0.18 * spectral_noise(rng, shape, 3.0 * k, 3.0 * k, 1.8))[..., None]
    if p["lichen"] > 0:
        d1, _, _ = worley(rng, shape, 0.5 * k, 0.5 * k, 2.0, 0.1 * k)
        patch = spectral_noise(rng, shape, 6.0 * k, 6.0 * k, 2.5) > 1.2 - 3.0 * p["lichen"]
        dots = ((d1 < 0.3) & patch).astype(np.float32)[..., None] * top[..., None]
        albedo += dots * (np.array([0.30, 0.36, 0.34], np.float32) - albedo)
    gloss = (p["specular"] * (0.3 + 0.7 * top)).astype(np.float32)
    return BarkRelief(height=(height * k).astype(np.float32), albedo=albedo.astype(np.float32), gloss=gloss,
                      high=top.astype(np.float32))


# --------------------------------------------------------------------------------- reflectance

def oren_nayar(surface: SurfaceShape, lambert: np.ndarray, light: np.ndarray, sigma: float) -> np.ndarray:
    """Oren–Nayar diffuse factor (replacing Lambert's n·l) for a camera along R's z axis and a
    lamp in direction `light` (3,): n·l (A + B max(0, cos Δφ) sin α tan β). (H, W) float32."""
    nx, ny, nz = surface.normal
    s2 = sigma * sigma
    a, b = 1.0 - 0.5 * s2 / (s2 + 0.33), 0.45 * s2 / (s2 + 0.09)
    lx, ly, lz = (np.float32(c) for c in light)
    cos_i, cos_r = np.clip(lambert, 0.0, 1.0), np.clip(nz, 1e-3, 1.0)
    # Light and view projected into the tangent plane; cos of the azimuth between them.
    tlx, tly, tlz = lx - nx * cos_i, ly - ny * cos_i, lz - nz * cos_i
    tvx, tvy, tvz = -nx * cos_r, -ny * cos_r, 1.0 - nz * cos_r
    dot = tlx * tvx + tly * tvy + tlz * tvz
    norms = np.sqrt((tlx * tlx + tly * tly + tlz * tlz) * (tvx * tvx + tvy * tvy + tvz * tvz)) + 1e-6
    cos_phi = np.maximum(dot / norms, 0.0)
    sin_i, sin_r = np.sqrt(1 - cos_i * cos_i), np.sqrt(1 - cos_r * cos_r)
    # α = max(θi, θr), β = min: sin α tan β from the sines and cosines without arccos.
    sin_alpha = np.where(cos_i < cos_r, sin_i, sin_r)
    tan_beta = np.where(cos_i < cos_r, sin_r / cos_r, sin_i / np.maximum(cos_i, 1e-3))
    return (cos_i * (a + b * cos_phi * sin_alpha * tan_beta)).astype(np.float32)


def ggx(surface: SurfaceShape, lambert: np.ndarray, n_dot_h: np.ndarray, roughness: float) -> np.ndarray:
    """GGX specular (Trowbridge–Reitz distribution, Schlick Fresnel of F0 = 0.04, Smith–Schlick
    visibility) times n·l for a camera along z. (H, W) float32."""
    alpha2 = np.float32(roughness ** 4)
    d = alpha2 / (np.pi * (n_dot_h * n_dot_h * (alpha2 - 1.0) + 1.0) ** 2)
    n_dot_v = np.clip(surface.normal[2], 1e-3, 1.0)
    n_dot_l = np.clip(lambert, 1e-3, 1.0)
    kk = np.float32((roughness + 1.0) ** 2 / 8.0)
    visibility = 1.0 / ((n_dot_l * (1 - kk) + kk) * (n_dot_v * (1 - kk) + kk) * 4.0)
    fresnel = 0.04 + 0.96 * (1.0 - n_dot_h) ** 5
    return (d * visibility * fresnel * n_dot_l).astype(np.float32)


def sky_irradiance(surface: SurfaceShape, toward: np.ndarray, bias: float) -> np.ndarray:
    """A sky dome's light on the bark: cavity occlusion squared (a cavity sees little sky) times
    (1 − bias + bias · max(n·toward, 0)), `toward` (3,) the dome's bright side. (H, W) float32."""
    nx, ny, nz = surface.normal
    facing = np.maximum(nx * np.float32(toward[0]) + ny * np.float32(toward[1]) + nz * np.float32(toward[2]), 0.0)
    return (surface.occlusion ** 2 * (1.0 - bias + bias * facing)).astype(np.float32)


# -------------------------------------------------------------------------------------- lights

def _direction(rng: np.random.Generator, above_deg: tuple[float, float]) -> np.ndarray:
    """A unit vector (3,) in R's axes `above_deg` above the frame plane, from any direction in it."""
    above = math.radians(float(rng.uniform(*above_deg)))
    around = float(rng.uniform(0.0, 2.0 * math.pi))
    return np.array([math.cos(above) * math.cos(around), math.cos(above) * math.sin(around), math.sin(above)])


def _lamp_at(name: str, position_cm: np.ndarray, power: float, colour: tuple[float, float, float]) -> Lamp:
    """A lamp at a position (3,) in cm from the frame's centre, R's axes."""
    x, y, z = (float(v) for v in position_cm / np.linalg.norm(position_cm))
    azimuth, elevation = math.degrees(math.atan2(y, z)), math.degrees(math.asin(max(-1.0, min(1.0, -x))))
    return Lamp(name=name, azimuth_deg=azimuth, elevation_deg=elevation, distance_cm=float(np.linalg.norm(position_cm)),
                power=power, colour=colour)


def slot_light(rng: np.random.Generator, slot: str) -> tuple[list[Lamp], dict]:
    """The low sun of one light slot and its sky: {"fill": share of the sun's power, "colour": BGR
    (3,), "toward": the dome's bright side (3,), "bias": how much brighter it is there, "gain":
    the exposure's factor on the auto exposure}. Each slot draws its own direction, so photos
    of one surface meet hard relief shadows falling different ways and different exposures."""
    direction = _direction(rng, SUN_ELEVATION_DEG)
    lamps = [_lamp_at("sun", direction * SUN_DISTANCE_CM, 1.0, temperature_tint(float(rng.uniform(2800.0, 6000.0))))]
    sky = {"fill": float(rng.uniform(*SKY_FILL)), "bias": 0.5,
           "colour": temperature_tint(float(rng.uniform(9000.0, 14000.0))),
           "toward": _direction(rng, (30.0, 80.0)),
           "gain": float(2.0 ** rng.uniform(-EXPOSURE_STOPS, EXPOSURE_STOPS))}
    return lamps, sky


def cellular_radiance(surface: SurfaceShape, albedo: np.ndarray, gloss: np.ndarray, px_per_cm: float,
                      lamps: list[Lamp], sky: dict, roughness: float) -> np.ndarray:
    """Radiance of R under a slot's lamps (Oren–Nayar + GGX, cast shadows, 1/r²) and its sky
    dome. albedo (H, W, 3), gloss (H, W) -> (H, W, 3) float32 linear BGR."""
    h, w = gloss.shape
    diffuse = np.zeros((h, w, 3), np.float32)
    specular = np.zeros((h, w, 3), np.float32)
    for lamp in lamps:
        light = lamp_light(surface, px_per_cm, lamp)
        direction = light_vector(lamp.azimuth_deg, lamp.elevation_deg)
        colour = np.asarray(lamp.colour, np.float32)
        diffuse += (light.irradiance * oren_nayar(surface, light.lambert, direction, roughness))[..., None] * colour
        specular += (light.irradiance * ggx(surface, light.lambert, light.n_dot_h, roughness))[..., None] * colour
    power = sum(lamp.power for lamp in lamps)
    dome = sky_irradiance(surface, sky["toward"], sky["bias"]) * np.float32(sky["fill"] * power)
    diffuse += dome[..., None] * np.asarray(sky["colour"], np.float32)
    return (albedo * diffuse + gloss[..., None] * specular).astype(np.float32)


# -------------------------------------------------------------------------------------- camera

def disc_optics(radiance: np.ndarray, ratio: float, scale: float, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Defocus as a pillbox (a disc of 0.5–1.6 photo pixels' radius) after the low-pass for the
    photo's sampling, in R (ratio = R pixels per photo pixel). radiance (H, W, C) -> same shape."""
    radius_photo = float(rng.uniform(0.5, 1.6)) * max(scale, 0.3)
    out = cv2.GaussianBlur(radiance, (0, 0), max(0.5 * math.sqrt(max(ratio * ratio - 1.0, 0.0)), 0.3))
    radius = radius_photo * ratio
    half = int(math.ceil(radius)) + 1
    sub = (np.arange(-half, half + 1, 0.25) + 0.125)[:, None]  # 4 × 4 supersampled coverage
    inside = (sub ** 2 + sub.T ** 2 <= radius * radius).astype(np.float32)
    size = 2 * half + 1
    kernel = inside[:4 * size, :4 * size].reshape(size, 4, size, 4).mean(axis=(1, 3))
    total = float(kernel.sum())
    if total > 0.0:  # else a disc narrower than the supersampling (small photos): no defocus beyond the low-pass
        out = cv2.filter2D(out, -1, kernel / np.float32(total))
    return out, {"defocus_disc_px": round(radius_photo, 3)}


def bayer_sensor(radiance: np.ndarray, exposure: float, rng: np.random.Generator) -> np.ndarray:
    """A raw sensor: white-balance error, vignetting (1 + s r²)⁻², an RGGB mosaic, Poisson–Gaussian
    noise in electrons, 12-bit raw, demosaicing, the sRGB curve and an unsharp mask.
    radiance (H, W, 3) float32 linear BGR -> (H, W, 3) uint8 BGR."""
    h, w = radiance.shape[:2]
    balance = np.exp(rng.normal(0.0, 0.08, 3)).astype(np.float32)
    balance[1] = 1.0
    xs = (np.arange(w, dtype=np.float32) - w / 2) / (0.5 * math.hypot(w, h))
    ys = (np.arange(h, dtype=np.float32) - h / 2) / (0.5 * math.hypot(w, h))
    vignette = (1.0 + np.float32(rng.uniform(0.25, 0.6)) * (xs[None, :] ** 2 + ys[:, None] ** 2)) ** -2
    signal = radiance * (balance * np.float32(exposure))
    mosaic = np.empty((h, w), np.float32)
    mosaic[0::2, 0::2] = signal[0::2, 0::2, 2]
    mosaic[0::2, 1::2] = signal[0::2, 1::2, 1]
    mosaic[1::2, 0::2] = signal[1::2, 0::2, 1]
    mosaic[1::2, 1::2] = signal[1::2, 1::2, 0]
    full_well, read = float(rng.uniform(1500.0, 6000.0)), float(rng.uniform(2.0, 8.0))
    electrons = np.maximum(mosaic * vignette, 0.0) * np.float32(full_well)
    noisy = electrons + np.sqrt(electrons + np.float32(read * read)) * rng.standard_normal((h, w), dtype=np.float32)
    raw = np.clip(noisy * np.float32(4095.0 / full_well), 0, 4095).astype(np.uint16)
    linear = cv2.cvtColor(raw, cv2.COLOR_BayerBG2BGR).astype(np.float32) / np.float32(4095.0)  # R at (0, 0)
    encoded = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055)
    amount = np.float32(rng.uniform(0.3, 0.8))
    sharpened = encoded + amount * (encoded - cv2.GaussianBlur(encoded, (0, 0), 1.2))
    return cv2.convertScaleAbs(sharpened, alpha=255.0)


# ------------------------------------------------------------------------------------- surface

def surface_params(task) -> dict:
    """A surface's parameters: its tree's (`sample_params`), each number jittered by ≈ 10 %."""
    from indexer.synth.dataset import _rng

    tree = sample_params(_rng(task.conf.seed, 4, task.tree_index))
    rng = _rng(task.conf.seed, 3, task.index, 0)
    jittered = {key: float(value * math.exp(rng.normal(0.0, 0.1))) for key, value in tree.items()}
    jittered["hue"] = min(jittered["hue"], 1.0)
    jittered["metric_exponent"] = max(jittered["metric_exponent"], 1.1)
    return jittered


def render_cellular_surface(task) -> dict:
    """Render and write the 12 photos of one surface of a `SurfaceTask` (three light slots in an
    order drawn per surface × four hand-held poses). Returns its manifest entry."""
    from indexer.synth.dataset import POSES_PER_LIGHT, SurfaceCamera, _rng, _rounded, auto_exposure

    class CellularCamera(SurfaceCamera):
        optics = staticmethod(disc_optics)
        sensor = staticmethod(bayer_sensor)
        jpeg_quality = (60, 91)

    conf = task.conf
    params = surface_params(task)
    rng = _rng(conf.seed, 3, task.index, 1)
    layout = Layout(conf.px_per_cm)
    k = layout.px_per_cm
    rows, cols = layout.window_slices()
    relief = make_cellular_relief(params, (rows.stop - rows.start, cols.stop - cols.start), k, rng)
    height, albedo, gloss = build_reference(layout, relief, params["trunk_radius_cm"], params["frame_top_cm"], rng)
    background = make_background(layout, relief.albedo.reshape(-1, 3).mean(axis=0), params["trunk_radius_cm"], rng)
    camera = CellularCamera(task, layout, height, albedo, gloss, background, rng)
    surface = surface_shape(height, k)
    for slot in rng.permutation(LIGHT_SLOTS):
        lamps, sky = slot_light(rng, str(slot))
        radiance = cellular_radiance(surface, albedo, gloss, k, lamps, sky, params["roughness"])
        exposure = auto_exposure(radiance, radiance[rows, cols]) * sky["gain"]
        behind = light_background(background, lamps[0])
        entries = [lamp_entry(lamp, "sun") for lamp in lamps]
        fields = {**light_entry(f"{GENERATOR}-{slot}", entries, ambient_fill=sky["fill"]),
                  "sky": {key: sky[key] for key in ("fill", "bias", "colour", "toward", "gain")}}
        for pose_index in range(POSES_PER_LIGHT):
            pose, homography = sample_pose(layout, conf.size, rng)
            camera.photograph(radiance, behind, exposure, pose, homography, str(slot), pose_index, entries[0], fields)
    return _rounded({"surface_id": task.surface_id, "tree_id": task.tree_id, "family": FAMILY,
                     "generator": GENERATOR, "generator_version": GENERATOR_VERSION, "params": params, "images": camera.images})
