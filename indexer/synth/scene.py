"""The scene around the bark: reference frame R, wooden frame with ArUco markers, the lamp
(shading, cast shadows), the camera (pose as a homography, blur, sensor) and the background.

Conventions (all documented in the manifest's `reference_frame`):
- R is the wooden frame seen orthographically from the front, in pixels, `px_per_cm` pixels per
  centimetre; pixel (row i, column j) has its centre at R coordinates (x, y) = (j, i), so a point
  c centimetres from R's top-left corner is at c * px_per_cm - 0.5.
- The trunk axis runs along R's x axis (the frame's long side, 50.5 cm inner window); the trunk
  bulges towards the camera around R's horizontal centre line.
- Light direction: the lamp sits on a tripod, `light_azimuth_deg` around the trunk (0 = in front,
  negative = "left", towards R's -y side; positive = "right", towards +y) and
  `light_elevation_deg` raised along the trunk (towards R's -x side). Unit vector towards the
  lamp, in R's (x right, y down, z towards the camera) axes:
  (-sin el, sin az cos el, cos az cos el).
- Markers: DICT_4X4_50 ids 0, 1, 2, 3 at the top-left, top-right, bottom-right, bottom-left
  corners of the frame, printed on white fabric stretched on the wood.
- Radiance is linear BGR float32; the sensor applies exposure, white balance, noise and gamma.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from indexer.core.frame import MARKER_IDS, THESIS_FRAME, marker_bits
from indexer.synth.relief import BarkRelief, fractal, value_noise

# The thesis's frame, from its one definition (`indexer.core.frame`).
WINDOW_CM = THESIS_FRAME.window_cm  # inner bark window (width along the trunk, height)
BORDER_CM = THESIS_FRAME.border_cm  # width of the wood around the window
MARKER_CM = THESIS_FRAME.marker_cm  # black ArUco square (6 × 6 cells of 1 cm, with its 1-cell black border)
FABRIC_CM = THESIS_FRAME.quiet_cm  # white fabric square the marker is printed on
NOMINAL_PHOTO_PX_PER_CM = 15.0  # at scale 1.0 in a 1600-pixel-wide photo
R_PX_PER_CM = 20.0  # reference frame resolution for a 1600-pixel-wide photo (≥ photo at scale 1.4)


@dataclass(frozen=True)
class Layout:
    """Geometry of the reference frame R for one resolution (px_per_cm)."""

    px_per_cm: float

    @property
    def width(self) -> int:
        return int(round((WINDOW_CM[0] + 2 * BORDER_CM) * self.px_per_cm))

    @property
    def height(self) -> int:
        return int(round((WINDOW_CM[1] + 2 * BORDER_CM) * self.px_per_cm))

    def to_px(self, cm: np.ndarray) -> np.ndarray:
        """Centimetres from R's top-left corner (..., 2) -> R pixel coordinates (..., 2)."""
        return np.asarray(cm, np.float64) * self.px_per_cm - 0.5

    def window_slices(self) -> tuple[slice, slice]:
        """Rows and columns of R covered by the bark window."""
        k = self.px_per_cm
        r0, c0 = int(round(BORDER_CM * k)), int(round(BORDER_CM * k))
        return slice(r0, int(round((BORDER_CM + WINDOW_CM[1]) * k))), slice(c0, int(round((BORDER_CM + WINDOW_CM[0]) * k)))

    def window_corners(self) -> np.ndarray:
        """Inner window corners in R (4, 2): top-left, top-right, bottom-right, bottom-left."""
        b, (w, h) = BORDER_CM, WINDOW_CM
        return self.to_px([[b, b], [b + w, b], [b + w, b + h], [b, b + h]])

    def marker_centres_cm(self) -> np.ndarray:
        """Marker centres (4, 2) in cm, ids 0..3 = top-left, top-right, bottom-right, bottom-left."""
        return THESIS_FRAME.marker_centres_cm()

    def marker_centres(self) -> np.ndarray:
        return self.to_px(self.marker_centres_cm())

    def square_corners(self, side_cm: float) -> np.ndarray:
        """Corners (4 markers, 4, 2) in R of squares of side `side_cm` centred on the markers."""
        offsets = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side_cm / 2
        return self.to_px(self.marker_centres_cm()[:, None, :] + offsets[None])


# ----------------------------------------------------------------------------------------- frame

def paint_markers(layout: Layout, albedo: np.ndarray, height: np.ndarray, gloss: np.ndarray,
                  top_cm: float, rng: np.random.Generator) -> None:
    """Paint the four fabric squares with their markers into R's albedo (H, W, 3), height (H, W)
    and gloss (H, W), in place, antialiased by 4 × 4 supersampling of the exact cell geometry."""
    k = layout.px_per_cm
    sub = (np.arange(4) + 0.5) / 4.0
    for marker_id, centre in zip(MARKER_IDS, layout.marker_centres_cm()):
        half = FABRIC_CM / 2
        c0, c1 = int(math.floor((centre[0] - half) * k)), int(math.ceil((centre[0] + half) * k))
        r0, r1 = int(math.floor((centre[1] - half) * k)), int(math.ceil((centre[1] + half) * k))
        # cm coordinates of 4 × 4 sub-samples of every pixel in the square's bounding box.
        xs = ((np.arange(c0, c1)[:, None] + sub[None]) / k).reshape(-1)
        ys = ((np.arange(r0, r1)[:, None] + sub[None]) / k).reshape(-1)
        gx, gy = np.meshgrid(xs - centre[0], ys - centre[1])
        fabric = (np.abs(gx) <= half) & (np.abs(gy) <= half)
        cell = MARKER_CM / 6
        inside = (np.abs(gx) < MARKER_CM / 2) & (np.abs(gy) < MARKER_CM / 2)
        ci = np.clip(((gx + MARKER_CM / 2) / cell).astype(int), 0, 5)
        ri = np.clip(((gy + MARKER_CM / 2) / cell).astype(int), 0, 5)
        black = inside & (marker_bits(marker_id)[ri, ci] > 0)
        shape = (r1 - r0, 4, c1 - c0, 4)
        fabric_cover = fabric.reshape(shape).mean(axis=(1, 3)).astype(np.float32)
        black_cover = black.reshape(shape).mean(axis=(1, 3)).astype(np.float32)
        region = (slice(r0, r1), slice(c0, c1))
        white = 0.78 * (1.0 + 0.03 * rng.standard_normal(fabric_cover.shape, dtype=np.float32))
        ink = 0.035
        value = (white + black_cover / np.maximum(fabric_cover, 1e-6) * (ink - white))
        value = np.where(fabric_cover > 0, value, 0.0)[..., None] * np.array([1.0, 1.0, 0.98], np.float32)
        a = fabric_cover[..., None]
        albedo[region] = (1 - a) * albedo[region] + a * value
        height[region] = np.maximum(height[region], fabric_cover * (top_cm + 0.05) * k + (1 - fabric_cover) * height[region])
        gloss[region] = (1 - fabric_cover) * gloss[region] + fabric_cover * 0.03


def build_reference(layout: Layout, relief: BarkRelief, trunk_radius_cm: float, frame_top_cm: float,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Assemble R: wooden frame, markers and the bark window (on the curved trunk).

    -> height (H_R, W_R) float32 in R pixels, albedo (H_R, W_R, 3) linear BGR, gloss (H_R, W_R).
    """
    k = layout.px_per_cm
    shape = (layout.height, layout.width)
    # Wood: four slats, grain along each slat, a little relief from the grain.
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    grain_x = fractal(rng, shape, 12 * k, 0.25 * k, 3)
    grain_y = fractal(rng, shape, 0.25 * k, 12 * k, 3)
    rows, cols = layout.window_slices()
    vertical_slat = (xs < cols.start) | (xs >= cols.stop)
    grain = np.where(vertical_slat, grain_y, grain_x)
    wood = np.array([0.20, 0.33, 0.45], np.float32) * rng.uniform(0.85, 1.1)
    albedo = wood * (1.0 + 0.12 * grain[..., None] + 0.06 * value_noise(rng, shape, 3 * k, 3 * k)[..., None])
    height = (frame_top_cm * k + 0.01 * k * grain).astype(np.float32)
    gloss = np.full(shape, 0.05, np.float32)
    paint_markers(layout, albedo, height, gloss, frame_top_cm, rng)
    # Bark window: relief on the trunk cylinder (crest on R's centre line, touching the frame's
    # underside), so the frame stands above the bark and casts shadows on it under side light.
    y_cm = (np.arange(rows.start, rows.stop, dtype=np.float32) + 0.5) / k - layout.height / k / 2
    sag = trunk_radius_cm - np.sqrt(np.maximum(trunk_radius_cm**2 - y_cm**2, 1.0))
    height[rows, cols] = relief.height - (sag * k)[:, None]
    albedo[rows, cols] = relief.albedo
    gloss[rows, cols] = relief.gloss
    return height, albedo.astype(np.float32), gloss


# ----------------------------------------------------------------------------------------- light

def light_vector(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector towards the lamp in R's axes (x, y, z): see the module docstring. -> (3,)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([-math.sin(el), math.sin(az) * math.cos(el), math.cos(az) * math.cos(el)])


def cast_shadows(height: np.ndarray, light: np.ndarray, softness: float = 0.7,
                 penumbra: float = 0.05, max_steps: int = 90) -> np.ndarray:
    """Visibility of a distant lamp from every pixel of a height field, by horizon marching.

    For each step t (pixels along the light's direction in the image plane) the height field is
    shifted by t and compared with the ray from the pixel to the lamp, which rises lz / |lxy| per
    pixel; the worst ratio of excess height to a penumbra that widens with t gives soft shadows.
    height (H, W) float32 in pixels, light (3,) unit vector -> (H, W) float32 in [0, 1] (1 = lit).
    """
    lx, ly, lz = (float(v) for v in light)
    planar = math.hypot(lx, ly)
    if planar < 1e-4:
        return np.ones_like(height)
    ux, uy, rise = lx / planar, ly / planar, lz / planar
    span = float(height.max() - height.min())
    reach = span / max(rise, 1e-3)
    steps, t = [], 1.0
    while t <= reach and len(steps) < max_steps:
        steps.append(t)
        t = t + 1.0 if t < 24 else t * 1.1
    worst = np.full(height.shape, -1.0, np.float32)
    w, h = height.shape[1], height.shape[0]
    for t in steps:
        shift = np.float32([[1, 0, t * ux], [0, 1, t * uy]])
        ahead = cv2.warpAffine(height, shift, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE)
        excess = (ahead - height - np.float32(t * rise)) * np.float32(1.0 / (softness + penumbra * t))
        np.maximum(worst, excess, out=worst)
    return np.clip(0.5 - worst, 0.0, 1.0)


@dataclass(frozen=True)
class Lamp:
    """One lamp placement: direction (azimuth, elevation), distance from the frame's centre (cm),
    power and colour (BGR multipliers). beam > 0 narrows its light to a cone: irradiance × cos^beam
    of the angle off the lamp's axis (which points at the frame's centre), as a flash's."""

    name: str
    azimuth_deg: float
    elevation_deg: float
    distance_cm: float
    power: float
    colour: tuple[float, float, float]
    beam: float = 0.0


@dataclass
class SurfaceShape:
    """What shading needs of a height field whatever the lamps: unit normals and the ambient
    occlusion of cavities. height, normal components and occlusion (H, W) float32."""

    height: np.ndarray
    normal: tuple[np.ndarray, np.ndarray, np.ndarray]
    occlusion: np.ndarray


@dataclass
class LampLight:
    """One lamp's light on a height field: irradiance (power, 1/r² fall-off, beam, cast shadows),
    the Lambert cosine, and n·h with the half vector towards a distant camera (specular). (H, W)
    float32 each."""

    irradiance: np.ndarray
    lambert: np.ndarray
    n_dot_h: np.ndarray


def surface_shape(height: np.ndarray, px_per_cm: float) -> SurfaceShape:
    """Normals and cavity occlusion of a height field (H, W) float32 in pixels."""
    k = px_per_cm
    gx = cv2.Sobel(height, cv2.CV_32F, 1, 0, ksize=3) * np.float32(0.125)
    gy = cv2.Sobel(height, cv2.CV_32F, 0, 1, ksize=3) * np.float32(0.125)
    inv_norm = 1.0 / np.sqrt(gx * gx + gy * gy + 1.0)
    cavity = np.maximum(cv2.GaussianBlur(height, (0, 0), 0.8 * k) - height, 0.0)
    return SurfaceShape(height=height, normal=(-gx * inv_norm, -gy * inv_norm, inv_norm),
                        occlusion=np.exp(-cavity / np.float32(0.9 * k)))


def lamp_light(surface: SurfaceShape, px_per_cm: float, lamp: Lamp) -> LampLight:
    """A point lamp on a height field: per-pixel direction and 1/r² fall-off, cast shadows."""
    k = px_per_cm
    height = surface.height
    h, w = height.shape
    nx, ny, nz = surface.normal
    direction = light_vector(lamp.azimuth_deg, lamp.elevation_deg)
    lamp_pos = np.array([w / 2, h / 2, 0.0]) + direction * lamp.distance_cm * k
    xs = np.arange(w, dtype=np.float32)[None, :]
    ys = np.arange(h, dtype=np.float32)[:, None]
    dx, dy, dz = np.float32(lamp_pos[0]) - xs, np.float32(lamp_pos[1]) - ys, np.float32(lamp_pos[2]) - height
    dist2 = dx * dx + dy * dy + dz * dz
    inv = 1.0 / np.sqrt(dist2)
    lx, ly, lz = dx * inv, dy * inv, dz * inv
    falloff = np.float32((lamp.distance_cm * k) ** 2) / dist2
    lambert = np.maximum(nx * lx + ny * ly + nz * lz, 0.0)
    hx, hy, hz = lx, ly, lz + 1.0
    hn = 1.0 / np.sqrt(hx * hx + hy * hy + hz * hz)
    n_dot_h = np.maximum((nx * hx + ny * hy + nz * hz) * hn, 0.0)
    visible = cast_shadows(height, direction)
    irradiance = np.float32(lamp.power) * falloff * visible
    if lamp.beam > 0:  # cosine of the angle between the lamp's axis and the ray to the pixel
        on_axis = np.maximum(lx * np.float32(direction[0]) + ly * np.float32(direction[1]) + lz * np.float32(direction[2]), 0.0)
        irradiance = irradiance * on_axis ** np.float32(lamp.beam)
    return LampLight(irradiance=irradiance, lambert=lambert, n_dot_h=n_dot_h)


def shade(height: np.ndarray, albedo: np.ndarray, gloss: np.ndarray, px_per_cm: float, lamp: Lamp,
          ambient: float = 0.035) -> np.ndarray:
    """Radiance of R under a lamp: Lambert with a point lamp's direction and 1/r² fall-off per
    pixel, a little Blinn-Phong specular, cast shadows and a cavity term for the ambient light.

    height (H, W) px, albedo (H, W, 3), gloss (H, W) -> (H, W, 3) float32 linear BGR.
    """
    surface = surface_shape(height, px_per_cm)
    light = lamp_light(surface, px_per_cm, lamp)
    specular = gloss * light.n_dot_h**40
    radiance = albedo * (light.irradiance * light.lambert + np.float32(ambient) * surface.occlusion)[..., None]
    radiance += (light.irradiance * specular)[..., None]
    return (radiance * np.array(lamp.colour, np.float32)).astype(np.float32)


def shade_lamps(surface: SurfaceShape, albedo: np.ndarray, gloss: np.ndarray,
                lights: list[tuple[LampLight, np.ndarray]], ambient: float, specular_exponent: float = 40.0) -> np.ndarray:
    """Radiance under several lamps at once, each (its light, its BGR colour × power (3,)), plus a
    white ambient term shaded by cavity occlusion; Blinn-Phong specular of `specular_exponent`.
    Summed per colour plane with OpenCV (a third of the time of numpy's broadcasting here).

    albedo (H, W, 3), gloss (H, W) -> (H, W, 3) float32 linear BGR.
    """
    ambient_plane = surface.occlusion * np.float32(ambient)
    diffuse = [ambient_plane.copy() for _ in range(3)]
    specular = [np.zeros_like(ambient_plane) for _ in range(3)]
    for light, colour in lights:
        lit = cv2.multiply(light.irradiance, light.lambert)
        shine = cv2.multiply(light.irradiance, cv2.pow(light.n_dot_h, float(specular_exponent)))
        for channel in range(3):
            weight = float(colour[channel])
            cv2.scaleAdd(lit, weight, diffuse[channel], dst=diffuse[channel])
            cv2.scaleAdd(shine, weight, specular[channel], dst=specular[channel])
    shine = cv2.multiply(cv2.merge([np.ascontiguousarray(gloss, np.float32)] * 3), cv2.merge(specular))
    return cv2.add(cv2.multiply(np.ascontiguousarray(albedo, np.float32), cv2.merge(diffuse)), shine)


def above_plane_deg(azimuth_deg: float, elevation_deg: float) -> float:
    """Angle of a lamp direction above the frame plane (90 = straight in front, 0 = grazing)."""
    return math.degrees(math.asin(float(np.clip(light_vector(azimuth_deg, elevation_deg)[2], -1.0, 1.0))))


def direction_angles(vector: np.ndarray) -> tuple[float, float]:
    """(azimuth, elevation) in degrees of a direction (3,) in R's axes (inverse of light_vector)."""
    x, y, z = (float(v) for v in np.asarray(vector, np.float64) / np.linalg.norm(vector))
    return math.degrees(math.atan2(y, z)), math.degrees(math.asin(float(np.clip(-x, -1.0, 1.0))))


# Camera spectral sensitivities (peak nm, width nm) of the B, G, R channels, Gaussian.
_CHANNEL_RESPONSE = ((460.0, 30.0), (540.0, 40.0), (600.0, 40.0))
WHITE_BALANCE_K = 5500.0  # the camera's white balance: a lamp of this temperature is neutral


def _black_body_bgr(kelvin: float) -> np.ndarray:
    wavelengths = np.arange(380.0, 781.0, 5.0)
    planck = wavelengths**-5.0 / np.expm1(1.4388e7 / (wavelengths * kelvin))  # second radiation constant, nm K
    return np.array([np.sum(planck * np.exp(-0.5 * ((wavelengths - peak) / width) ** 2))
                     for peak, width in _CHANNEL_RESPONSE])


def temperature_tint(kelvin: float) -> tuple[float, float, float]:
    """BGR multipliers of a black-body lamp at `kelvin` seen by a camera balanced for
    WHITE_BALANCE_K (green = 1): Planck's law through Gaussian channel sensitivities. 2700 K (a
    tungsten bulb) comes out orange, 6500 K a little blue."""
    bgr = _black_body_bgr(kelvin) / _black_body_bgr(WHITE_BALANCE_K)
    return tuple(float(v) for v in bgr / bgr[1])


# ------------------------------------------------------------------------------------ background

BACKGROUND_MARGIN_CM = 130.0  # how far the background canvas extends beyond R on each side
BACKGROUND_DOWNSCALE = 8.0  # the background canvas has px_per_cm / 8 pixels per cm


@dataclass
class Background:
    """What the photo shows beyond the frame, in the frame's plane and coarse (blurry once
    warped): the rest of the trunk (a cylinder along R's x axis with coarse furrows) and, beyond
    its sides, dark night foliage far behind. Arrays (Hb, Wb[, 3]) float32; positions in cm
    from R's centre; `to_r` (3, 3) maps canvas pixels to R pixels."""

    x_cm: np.ndarray
    y_cm: np.ndarray
    normal: tuple[np.ndarray, np.ndarray, np.ndarray]
    bulge_cm: np.ndarray
    albedo: np.ndarray
    foliage: np.ndarray
    trunk_weight: np.ndarray
    to_r: np.ndarray


def make_background(layout: Layout, surface_albedo_mean: np.ndarray, trunk_radius_cm: float,
                    rng: np.random.Generator) -> Background:
    k = layout.px_per_cm
    kb = k / BACKGROUND_DOWNSCALE
    x0 = y0 = -BACKGROUND_MARGIN_CM
    width = int((layout.width / k + 2 * BACKGROUND_MARGIN_CM) * kb)
    height = int((layout.height / k + 2 * BACKGROUND_MARGIN_CM) * kb)
    shape = (height, width)
    x_cm = ((np.arange(width) + 0.5) / kb + x0 - layout.width / k / 2).astype(np.float32)[None, :]
    y_cm = ((np.arange(height) + 0.5) / kb + y0 - layout.height / k / 2).astype(np.float32)[:, None]
    radius = trunk_radius_cm * (1.0 + 0.03 * np.sin(x_cm / 37.0 + rng.uniform(0, 6)))
    across = y_cm / radius
    on_trunk = (np.abs(across) < 1.0).astype(np.float32)
    across = np.clip(across, -0.995, 0.995)
    relief = fractal(rng, shape, 10 * kb, 2 * kb, 3)
    ny = across + 0.3 * np.gradient(relief, axis=0)
    nx = 0.3 * np.gradient(relief, axis=1)
    nz = np.sqrt(1 - across**2)
    norm = np.sqrt(nx**2 + ny**2 + nz**2)
    albedo = 0.6 * surface_albedo_mean.astype(np.float32) * np.exp(0.35 * fractal(rng, shape, 3 * kb, 1.5 * kb, 3))[..., None]
    albedo *= (0.6 + 0.4 * (relief > -0.3))[..., None]
    leaves = np.clip(fractal(rng, shape, 9 * kb, 9 * kb, 3), -2, 3)
    leaf_colour = (np.array([0.006, 0.012, 0.009]) + 0.006 * rng.random(3)).astype(np.float32)
    to_r = np.array([[k / kb, 0, (0.5 / kb + x0) * k - 0.5],
                     [0, k / kb, (0.5 / kb + y0) * k - 0.5],
                     [0, 0, 1]])
    return Background(
        x_cm=x_cm, y_cm=y_cm, normal=(nx / norm, ny / norm, nz / norm),
        bulge_cm=((nz - 1) * trunk_radius_cm).astype(np.float32), albedo=albedo.astype(np.float32),
        foliage=(leaf_colour * np.exp(0.7 * leaves)[..., None]).astype(np.float32),
        trunk_weight=cv2.GaussianBlur(on_trunk, (0, 0), 0.6)[..., None], to_r=to_r,
    )


def light_background(background: Background, lamp: Lamp) -> np.ndarray:
    """The background under one lamp (Lambert, 1/r² fall-off, the lamp's beam; foliage unlit).
    -> (Hb, Wb, 3)."""
    direction = light_vector(lamp.azimuth_deg, lamp.elevation_deg)
    lamp_pos = (direction * lamp.distance_cm).astype(np.float32)
    dx = lamp_pos[0] - background.x_cm
    dy = lamp_pos[1] - background.y_cm
    dz = lamp_pos[2] - background.bulge_cm
    dist2 = dx * dx + dy * dy + dz * dz
    nx, ny, nz = background.normal
    lambert = np.maximum((nx * dx + ny * dy + nz * dz) / np.sqrt(dist2), 0)
    falloff = np.float32(lamp.distance_cm**2) / dist2
    if lamp.beam > 0:
        u = direction.astype(np.float32)
        on_axis = np.maximum((dx * u[0] + dy * u[1] + dz * u[2]) / np.sqrt(dist2), 0.0)
        falloff = falloff * on_axis ** np.float32(lamp.beam)
    trunk = background.albedo * (np.float32(lamp.power) * falloff * lambert + np.float32(0.03))[..., None]
    w = background.trunk_weight
    return ((w * trunk + (1 - w) * background.foliage) * np.array(lamp.colour, np.float32)).astype(np.float32)


# ---------------------------------------------------------------------------------------- camera

@dataclass(frozen=True)
class Pose:
    rotation_deg: float
    scale: float
    tilt_x_deg: float
    tilt_y_deg: float
    shift_px: tuple[float, float]


def rotation_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    """R = Rz(rz) @ Rx(rx) @ Ry(ry), angles in degrees. -> (3, 3)."""
    a, b, c = (math.radians(v) for v in (rx, ry, rz))
    mx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    my = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    mz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    return mz @ mx @ my


def pose_homography(layout: Layout, pose: Pose, size: tuple[int, int]) -> np.ndarray:
    """Homography (3, 3) from R pixels to photo pixels: the frame plane rotated and tilted in
    front of a pinhole camera (focal 1.1 × width) at the distance that gives `pose.scale`."""
    w, h = size
    focal = 1.1 * w
    px_per_cm = NOMINAL_PHOTO_PX_PER_CM * photo_scale(size) * pose.scale
    distance = focal / px_per_cm
    corners_r = np.array([[0, 0], [layout.width - 1, 0], [layout.width - 1, layout.height - 1], [0, layout.height - 1]], np.float64)
    centre = np.array([(layout.width - 1) / 2, (layout.height - 1) / 2])
    cm = (corners_r - centre) / layout.px_per_cm
    points = np.c_[cm, np.zeros(4)] @ rotation_matrix(pose.tilt_x_deg, pose.tilt_y_deg, pose.rotation_deg).T
    points[:, 2] += distance
    image = focal * points[:, :2] / points[:, 2:3] + np.array([w / 2 + pose.shift_px[0], h / 2 + pose.shift_px[1]])
    homography = cv2.getPerspectiveTransform(corners_r.astype(np.float32), image.astype(np.float32))
    return homography / homography[2, 2]


def camera_position(layout: Layout, pose: Pose, size: tuple[int, int]) -> np.ndarray:
    """Where the camera of `pose` is, in cm from the frame's centre in R's axes (x, y, z towards
    the camera) -> (3,): the pinhole of `pose_homography` (its principal-point shift left out)."""
    focal = 1.1 * size[0]
    distance = focal / (NOMINAL_PHOTO_PX_PER_CM * photo_scale(size) * pose.scale)
    rotation = rotation_matrix(pose.tilt_x_deg, pose.tilt_y_deg, pose.rotation_deg)
    # frame point p -> camera rotation @ p + (0, 0, distance); the pinhole is at camera 0, and
    # R's z axis points the other way from the camera's viewing axis.
    pinhole = -distance * rotation[2]
    return np.array([pinhole[0], pinhole[1], -pinhole[2]])


def project(points: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """Map points (..., 2) through a homography (3, 3). -> (..., 2) float64."""
    flat = np.asarray(points, np.float64).reshape(-1, 2)
    mapped = np.c_[flat, np.ones(len(flat))] @ homography.T
    return (mapped[:, :2] / mapped[:, 2:3]).reshape(np.shape(points))


def photo_scale(size: tuple[int, int]) -> float:
    """Resolution factor of a photo size relative to 1600 × 1200."""
    return min(size[0] / 1600.0, size[1] / 1200.0)


def sample_pose(layout: Layout, size: tuple[int, int], rng: np.random.Generator) -> tuple[Pose, np.ndarray]:
    """A hand-held camera pose (rotation ±40°, scale 0.7–1.4, tilt ±22°, small shift) whose photo
    shows all four fabric squares with a margin; rejection sampling, then shrinking if unlucky."""
    w, h = size
    margin = 0.02 * w
    squares = layout.square_corners(FABRIC_CM).reshape(-1, 2)
    pose = None
    for attempt in range(200):
        pose = Pose(
            rotation_deg=float(rng.uniform(-40, 40)),
            scale=float(np.exp(rng.uniform(math.log(0.7), math.log(1.4)))),
            tilt_x_deg=float(rng.uniform(-22, 22)),
            tilt_y_deg=float(rng.uniform(-22, 22)),
            shift_px=(float(rng.normal(0, 0.04 * w)), float(rng.normal(0, 0.04 * h))),
        )
        if attempt >= 150:  # keep the sampled angles, fall back to the smallest scale, centred
            pose = Pose(pose.rotation_deg, 0.7, pose.tilt_x_deg * 0.5, pose.tilt_y_deg * 0.5, (0.0, 0.0))
        homography = pose_homography(layout, pose, size)
        seen = project(squares, homography)
        if (seen.min(axis=0) >= margin).all() and (seen[:, 0] <= w - 1 - margin).all() and (seen[:, 1] <= h - 1 - margin).all():
            return pose, homography
    raise RuntimeError(f"cannot fit the frame into a {w}x{h} photo")


@lru_cache(maxsize=4)
def vignetting(size: tuple[int, int]) -> np.ndarray:
    """Lens fall-off towards the corners. -> (H, W, 3) float32 in (0, 1]."""
    w, h = size
    xs = (np.arange(w, dtype=np.float32) - w / 2) / (0.5 * math.hypot(w, h))
    ys = (np.arange(h, dtype=np.float32) - h / 2) / (0.5 * math.hypot(w, h))
    r2 = xs[None, :] ** 2 + ys[:, None] ** 2
    return cv2.merge([(1.0 - 0.28 * r2).astype(np.float32)] * 3)


def optics_in_r(radiance: np.ndarray, ratio: float, scale: float, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Low-pass R for the photo's sampling, defocus (Gaussian) and sometimes hand-shake motion
    blur, applied in R before the warp (ratio = R pixels per photo pixel), which is much cheaper
    than blurring the full photo and the same up to the homography's small local distortion.

    radiance (H, W, C) float32 -> same shape; info with the blur sizes in photo pixels.
    """
    defocus = float(rng.uniform(0.35, 1.0)) * max(scale, 0.3)
    anti_alias = 0.5 * math.sqrt(max(ratio * ratio - 1.0, 0.0))
    sigma = math.sqrt(anti_alias**2 + (defocus * ratio) ** 2)
    out = cv2.GaussianBlur(radiance, (0, 0), sigma)
    info = {"defocus_sigma_px": round(defocus, 3), "motion_px": 0.0}
    if rng.random() < 0.3:
        length_photo = float(rng.uniform(1.5, 3.5)) * max(scale, 0.3)
        length = length_photo * ratio
        angle = math.radians(float(rng.uniform(0, 180)))
        half = int(math.ceil(length / 2)) + 1
        kernel = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
        d = np.array([math.cos(angle), math.sin(angle)]) * length / 2
        start = np.round((half - d) * 16).astype(int)
        end = np.round((half + d) * 16).astype(int)
        cv2.line(kernel, tuple(int(v) for v in start), tuple(int(v) for v in end), 1.0, 1, cv2.LINE_AA, shift=4)
        kernel /= kernel.sum()
        out = cv2.filter2D(out, -1, kernel)
        info["motion_px"] = round(length_photo, 2)
    return out, info


@lru_cache(maxsize=2)
def noise_bank(size: tuple[int, int]) -> np.ndarray:
    """Unit Gaussian noise a little larger than a photo, made once per process from a fixed seed;
    each photo takes its own random crop of it. -> (H + 64, W + 64, 3) float32."""
    w, h = size
    rng = np.random.default_rng(np.random.SeedSequence(20_240_501))
    return rng.standard_normal((h + 64, w + 64, 3), dtype=np.float32)


def sensor(radiance: np.ndarray, exposure: float, rng: np.random.Generator) -> np.ndarray:
    """Camera: exposure, white-balance error, vignetting, gamma 1/2 with sensor noise.

    Shot noise (variance ∝ signal) becomes of constant size after a square-root encoding
    (Anscombe), so the noise is added after the gamma, plus a little more in the darks for the
    read noise. radiance (H, W, 3) float32 linear BGR -> (H, W, 3) uint8 BGR.
    """
    h, w = radiance.shape[:2]
    balance = np.exp(rng.normal(0, 0.05, 3))
    balance[1] = 1.0
    gains = np.diag(balance * float(exposure)).astype(np.float32)
    signal = cv2.multiply(cv2.transform(radiance, gains), vignetting((w, h)))
    encoded = cv2.sqrt(cv2.max(signal, 0.0))
    sigma = 0.5 * math.sqrt(float(rng.uniform(0.0004, 0.0012))) + float(rng.uniform(0.002, 0.005))
    ox, oy = (int(v) for v in rng.integers(0, 64, 2))
    noise = noise_bank((w, h))[oy:oy + h, ox:ox + w]
    encoded = cv2.scaleAdd(noise, sigma, encoded)
    return cv2.convertScaleAbs(encoded, alpha=255.0)
