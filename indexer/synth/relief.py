"""Bark relief and albedo: the physical surface that the lamp lights.

A surface is a height field (metres would do; here centimetres, then R pixels) plus an albedo
map, both on a grid of R pixels. The trunk axis runs along R's x axis (the frame's long side).

Families:
- ``elm``: corky ridges separated by deep furrows that run along the trunk and interlace in a
  diamond network (zero-sets of a noise field stretched along the trunk, warped, two networks
  combined), with cross-cracks and cork roughness on the ridge tops.
- ``redpine``: flat plates split by deep cracks (an anisotropic Voronoi tessellation with jagged,
  warped edges), each plate at its own level, made of thin flakes with small steps between them
  and raised, flaky plate edges.

- ``lenticel``: smooth bark (beech, cherry): low undulations, fine creases across the trunk,
  colour bands, and lenticels — short raised dashes across the trunk with a dark slit.
- ``birch``: papery strips around the trunk (anisotropic Voronoi cells, long across the trunk);
  some peel back from their edges into curled rolls over darker inner bark; thin dark lenticel
  dashes, hairline tears between strips and black fissured patches.
- ``blocky``: deep V-shaped furrows around rectangular blocks (oak, hickory), each block tilted
  and domed, with rough tops split by fine fissures along the trunk.

The last three also draw a `relief_scale` (0.7–1.4): every length and depth of the surface is
multiplied by it, so that their bark comes at many sizes for one set of shape parameters.

On top of all: lichen on the high parts, moss in the low parts, wet (dark, glossy) patches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from indexer.core.naming import FAMILIES


@dataclass
class BarkRelief:
    """The relief and reflectance of one bark surface on an (H, W) grid of R pixels.

    height: (H, W) float32 in R pixels (ridge tops ≈ 0, furrows negative).
    albedo: (H, W, 3) float32 linear BGR reflectance.
    gloss: (H, W) float32 specular weight (wet patches are glossier).
    high: (H, W) float32 in [0, 1], 1 on ridge / plate tops (used for lichen and cavities).
    """

    height: np.ndarray
    albedo: np.ndarray
    gloss: np.ndarray
    high: np.ndarray


def smoothstep(x: np.ndarray) -> np.ndarray:
    """Hermite ramp of x clipped to [0, 1]; same shape as x."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def value_noise(rng: np.random.Generator, shape: tuple[int, int], cell_x: float, cell_y: float) -> np.ndarray:
    """Smooth random field with correlation lengths cell_x, cell_y (pixels). -> (H, W) float32, std ≈ 1."""
    h, w = shape
    cell_x, cell_y = max(cell_x, 1.0), max(cell_y, 1.0)
    gw, gh = int(w / cell_x) + 4, int(h / cell_y) + 4
    grid = rng.standard_normal((gh, gw), dtype=np.float32)
    up = cv2.resize(grid, (int(round(gw * cell_x)), int(round(gh * cell_y))), interpolation=cv2.INTER_CUBIC)
    ox = int(rng.integers(0, max(1, up.shape[1] - w - int(cell_x)))) + int(cell_x) // 2
    oy = int(rng.integers(0, max(1, up.shape[0] - h - int(cell_y)))) + int(cell_y) // 2
    field = up[oy:oy + h, ox:ox + w]
    if field.shape != (h, w):  # very large cells: the grid is a little short; pad by reflection
        field = cv2.copyMakeBorder(field, 0, h - field.shape[0], 0, w - field.shape[1], cv2.BORDER_REFLECT)
    return field / (float(field.std()) + 1e-6)


def fractal(rng: np.random.Generator, shape: tuple[int, int], cell_x: float, cell_y: float,
            octaves: int = 3, gain: float = 0.5) -> np.ndarray:
    """Sum of value-noise octaves (each half the cell of the previous). -> (H, W) float32, std ≈ 1."""
    total = np.zeros(shape, np.float32)
    amp = 1.0
    for i in range(octaves):
        total += amp * value_noise(rng, shape, cell_x / 2**i, cell_y / 2**i)
        amp *= gain
    return total / (float(total.std()) + 1e-6)


def warp(field: np.ndarray, dx: np.ndarray, dy: np.ndarray, nearest: bool = False) -> np.ndarray:
    """Sample field (H, W) at (x + dx, y + dy). -> (H, W) same dtype."""
    h, w = field.shape[:2]
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(field, xs + dx, ys + dy, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REFLECT)


def coverage_mask(field: np.ndarray, coverage: float, softness: float = 0.35) -> np.ndarray:
    """Soft mask covering about `coverage` of the area where `field` (H, W) is highest. -> (H, W) float32."""
    if coverage <= 0.0:
        return np.zeros_like(field)
    threshold = float(np.quantile(field[::7, ::7], 1.0 - coverage))
    return smoothstep((field - threshold) / softness + 0.5)


def voronoi_labels(rng: np.random.Generator, shape: tuple[int, int], cell_x: float, cell_y: float,
                   jag: float, jag_cell: float) -> tuple[np.ndarray, int]:
    """Anisotropic Voronoi cells (about cell_x × cell_y pixels) with edges displaced by up to `jag`
    pixels of noise of correlation `jag_cell`. -> labels (H, W) int32 in [0, n), n."""
    h, w = shape
    base = 12.0  # cell side in the isotropic working grid
    sx, sy = cell_x / base, cell_y / base
    gw, gh = int(w / sx) + 3 * int(base), int(h / sy) + 3 * int(base)
    seeds = np.full((gh, gw), 255, np.uint8)
    ny, nx = int(gh / base) + 1, int(gw / base) + 1
    centres = (np.stack(np.meshgrid(np.arange(nx), np.arange(ny)), -1).reshape(-1, 2) + 0.5) * base
    centres += rng.uniform(-0.45 * base, 0.45 * base, centres.shape)
    cx = np.clip(centres[:, 0].astype(int), 0, gw - 1)
    cy = np.clip(centres[:, 1].astype(int), 0, gh - 1)
    seeds[cy, cx] = 0
    _, labels = cv2.distanceTransformWithLabels(seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    n = int(labels.max()) + 1
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    jx = jag * value_noise(rng, shape, jag_cell, jag_cell)
    jy = jag * value_noise(rng, shape, jag_cell, jag_cell)
    map_x = (xs + jx) / sx + base
    map_y = (ys + jy) / sy + base
    out = cv2.remap(labels.astype(np.float32), map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REFLECT)
    return out.astype(np.int32), n


def cell_edges(labels: np.ndarray) -> np.ndarray:
    """Pixels on the border between two labels. labels (H, W) -> (H, W) bool."""
    edge = np.zeros(labels.shape, bool)
    edge[:, 1:] |= labels[:, 1:] != labels[:, :-1]
    edge[1:, :] |= labels[1:, :] != labels[:-1, :]
    return edge


def label_centres_x(labels: np.ndarray, n: int) -> np.ndarray:
    """Mean column of each label's pixels. labels (H, W) int in [0, n) -> (n,) float32."""
    xs = np.broadcast_to(np.arange(labels.shape[1], dtype=np.float64)[None, :], labels.shape)
    counts = np.maximum(np.bincount(labels.ravel(), minlength=n), 1)
    return (np.bincount(labels.ravel(), weights=xs.ravel(), minlength=n) / counts).astype(np.float32)


def distance_to(mask: np.ndarray) -> np.ndarray:
    """Euclidean distance (pixels) of every pixel to the nearest True pixel of mask (H, W)."""
    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)


def dashes(rng: np.random.Generator, shape: tuple[int, int], k: float, per_cm2: float, length_cm: float,
           width_cm: float, inner: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """Short dashes across the trunk (along R's y axis), as antialiased filled ellipses: about
    `per_cm2` per square centimetre, lengths and widths log-normal around the given sizes, each
    turned a few degrees. -> (outline, core) (H, W) float32 in [0, 1]: the dash and its inner
    `inner` fraction (a lenticel's slit)."""
    h, w = shape
    count = int(rng.poisson(per_cm2 * h * w / (k * k)))
    outline = np.zeros(shape, np.uint8)
    core = np.zeros(shape, np.uint8)
    sub = 16  # cv2's shift=4 sub-pixel units
    xs, ys = rng.uniform(0, w, count), rng.uniform(0, h, count)
    half_lengths = 0.5 * length_cm * k * np.exp(rng.normal(0, 0.35, count))
    half_widths = np.maximum(0.5 * width_cm * k * np.exp(rng.normal(0, 0.25, count)), 0.5)
    angles = 90.0 + rng.normal(0, 6.0, count)
    for x, y, a, b, angle in zip(xs, ys, half_lengths, half_widths, angles):
        centre = (int(x * sub), int(y * sub))
        cv2.ellipse(outline, centre, (int(a * sub), int(b * sub)), float(angle), 0, 360, 255, -1, cv2.LINE_AA, 4)
        cv2.ellipse(core, centre, (int(inner * a * sub), int(max(inner * b, 0.35) * sub)), float(angle), 0, 360, 255,
                    -1, cv2.LINE_AA, 4)
    return outline.astype(np.float32) / 255.0, core.astype(np.float32) / 255.0


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def sample_params(family: str, rng: np.random.Generator) -> dict:
    """Random relief parameters of one surface (centimetres, fractions)."""
    u = rng.uniform
    if family == "elm":
        return {
            "ridge_spacing_cm": u(1.2, 2.3), "ridge_length_cm": u(7.0, 16.0),
            "furrow_width": u(0.4, 0.65), "depth_cm": u(1.0, 1.9), "interlace": u(0.35, 0.75),
            "warp_cm": u(0.3, 1.0), "cork": u(0.08, 0.2), "cross_cracks": u(0.15, 0.45),
            **_cover_params(rng),
        }
    if family == "redpine":
        return {
            "plate_length_cm": u(5.0, 11.0), "plate_width_cm": u(2.5, 5.0), "crack_depth_cm": u(0.9, 1.7),
            "crack_width_cm": u(0.3, 0.65), "plate_relief_cm": u(0.1, 0.35), "flake_cm": u(0.9, 1.8),
            "flake_step_cm": u(0.1, 0.25), "jag_cm": u(0.15, 0.45), "lip_cm": u(0.05, 0.2),
            **_cover_params(rng),
        }
    if family == "lenticel":
        return {
            "relief_scale": _log_uniform(rng, 0.7, 1.4), "undulation_cm": u(0.1, 0.4),
            "crease_cm": u(0.02, 0.08), "lenticels_per_cm2": u(0.15, 0.8), "lenticel_length_cm": u(0.6, 2.2),
            "lenticel_width_cm": u(0.1, 0.25), "lenticel_height_cm": u(0.04, 0.12), "cherry": u(0.0, 1.0),
            "banding": u(0.0, 1.0), **_cover_params(rng),
        }
    if family == "birch":
        return {
            "relief_scale": _log_uniform(rng, 0.7, 1.4), "strip_width_cm": u(1.0, 3.0),
            "strip_length_cm": u(4.0, 12.0), "peel": u(0.15, 0.5), "curl_cm": u(0.1, 0.3),
            "curl_height_cm": u(0.15, 0.5), "jag_cm": u(0.1, 0.4), "lenticels_per_cm2": u(0.08, 0.4),
            "lenticel_length_cm": u(0.5, 2.5), "dark_patches": u(0.0, 0.1), "cream": u(0.0, 1.0),
            **_cover_params(rng),
        }
    if family == "blocky":
        return {
            "relief_scale": _log_uniform(rng, 0.7, 1.4), "block_length_cm": u(3.0, 8.0),
            "block_width_cm": u(1.2, 3.0), "furrow_depth_cm": u(1.4, 2.8), "furrow_width_cm": u(0.4, 1.0),
            "dome_cm": u(0.1, 0.4), "tilt_cm": u(0.1, 0.4), "fissures": u(0.2, 0.6), "jag_cm": u(0.2, 0.6),
            "roughness": u(0.06, 0.15), **_cover_params(rng),
        }
    raise ValueError(f"unknown bark family {family!r}; expected one of {FAMILIES}")


def _cover_params(rng: np.random.Generator) -> dict:
    return {"lichen": rng.uniform(0.0, 0.22), "moss": rng.uniform(0.0, 0.12), "wet": rng.uniform(0.0, 0.3),
            "tint": rng.uniform(-1.0, 1.0), "brightness": rng.uniform(0.8, 1.2)}


def _elm(rng: np.random.Generator, shape: tuple[int, int], k: float, p: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Elm relief. -> height (H, W) cm, ridge mask (H, W) in [0, 1], albedo (H, W, 3)."""
    spacing, length = p["ridge_spacing_cm"] * k, p["ridge_length_cm"] * k
    wx = p["warp_cm"] * k * value_noise(rng, shape, 6 * k, 3 * k)
    wy = p["warp_cm"] * k * value_noise(rng, shape, 6 * k, 3 * k)
    n1 = warp(fractal(rng, shape, length, spacing, 3, 0.45), wx, wy)
    n2 = warp(fractal(rng, shape, 0.6 * length, 1.7 * spacing, 2, 0.4), wx, wy)
    # Furrows follow the zero-sets of n1 (long, along the trunk, meandering) and, shallower and
    # shorter, of n2 (the cross-links that make the ridges interlace); flat ridge tops, steep walls.
    fw, wall = p["furrow_width"], 0.3
    ridge1 = smoothstep((np.abs(n1) - fw) / wall + 0.5)
    ridge2 = smoothstep((np.abs(n2) - 0.5 * fw) / wall + 0.5)
    ridge = np.minimum(ridge1, 1.0 - p["interlace"] * (1.0 - ridge2))
    depth = p["depth_cm"]
    trough = np.clip(1.0 - np.abs(n1) / fw, 0.0, 1.0)  # deepest along the furrow's middle
    height = depth * (ridge - 1.0) - 0.3 * depth * trough * (1.0 - ridge)
    # Ridge tops: cork roughness and cracks across the ridges.
    height += depth * p["cork"] * fractal(rng, shape, 0.7 * k, 0.5 * k, 3) * ridge
    cross = np.abs(value_noise(rng, shape, 0.8 * k, 4.0 * k))  # zero-sets run across the trunk
    patches = smoothstep(value_noise(rng, shape, 3.0 * k, 2.0 * k) + 0.3)
    height -= depth * p["cross_cracks"] * (1.0 - smoothstep(cross / 0.09)) * ridge * patches
    height += 0.04 * depth * value_noise(rng, shape, 1.5 * k, 0.12 * k)  # fibres along the trunk
    height += 0.025 * depth * value_noise(rng, shape, 0.25 * k, 0.25 * k)
    # Colour: weathered grey-brown ridges, darker brown furrows.
    ridge_colour = np.array([0.16, 0.18, 0.20], np.float32)
    top_colour = np.array([0.22, 0.23, 0.24], np.float32)
    furrow_colour = np.array([0.035, 0.05, 0.075], np.float32)
    weather = smoothstep(0.5 + 0.5 * fractal(rng, shape, 2 * k, 1.2 * k, 2))[..., None]
    r = ridge[..., None]
    albedo = furrow_colour + r * ((1 - weather) * ridge_colour + weather * top_colour - furrow_colour)
    return height, ridge, albedo


def _redpine(rng: np.random.Generator, shape: tuple[int, int], k: float, p: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Red-pine relief. -> height (H, W) cm, plate mask (H, W) in [0, 1], albedo (H, W, 3)."""
    labels, n = voronoi_labels(rng, shape, p["plate_length_cm"] * k, p["plate_width_cm"] * k,
                               p["jag_cm"] * k, 0.8 * k)
    crack_dist = distance_to(cell_edges(labels)) / k  # cm to the nearest crack
    cw = p["crack_width_cm"] * (1.0 + 0.35 * value_noise(rng, shape, 3 * k, 3 * k))
    crack = np.clip(1.0 - crack_dist / np.maximum(cw, 0.08), 0.0, 1.0) ** 0.7
    plate = 1.0 - crack
    plate_level = rng.uniform(0.0, 1.0, n).astype(np.float32)[labels]
    height = -p["crack_depth_cm"] * crack
    height += p["plate_relief_cm"] * (plate_level + 0.5 * value_noise(rng, shape, 3 * k, 2 * k)) * plate
    lip = np.exp(-((crack_dist - cw) / (0.5 * cw)) ** 2)
    height += p["lip_cm"] * lip * (0.5 + 0.5 * value_noise(rng, shape, 0.6 * k, 0.6 * k))
    # Flakes: thin scales on each plate with small steps at their edges.
    flakes, m = voronoi_labels(rng, shape, 1.7 * p["flake_cm"] * k, p["flake_cm"] * k, 0.3 * k, 0.3 * k)
    flake_level = rng.uniform(0.0, 1.0, m).astype(np.float32)
    flake_edge = distance_to(cell_edges(flakes)) / k
    curl = np.exp(-flake_edge / 0.12) * (flake_level[flakes] > 0.4)  # some flake edges curl up
    height += (p["flake_step_cm"] * (flake_level[flakes] + 0.6 * curl)) * plate
    height += 0.012 * value_noise(rng, shape, 0.2 * k, 0.2 * k)
    # Colour: orange-red fresh flakes, grey weathered flakes, near-black cracks.
    fresh = np.array([0.07, 0.13, 0.27], np.float32)
    grey = np.array([0.13, 0.14, 0.16], np.float32)
    crack_colour = np.array([0.025, 0.03, 0.04], np.float32)
    weathering = np.clip(rng.beta(1.5, 2.5, m).astype(np.float32)[flakes]
                         + 0.25 * value_noise(rng, shape, 4 * k, 4 * k), 0, 1)[..., None]
    plate_albedo = (1 - weathering) * fresh + weathering * grey
    plate_albedo *= (0.8 + 0.4 * rng.uniform(0, 1, n).astype(np.float32)[labels])[..., None]
    albedo = crack_colour + plate[..., None] * (plate_albedo - crack_colour)
    return height, plate, albedo


def _lenticel(rng: np.random.Generator, shape: tuple[int, int], k: float, p: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth bark with lenticels. -> height (H, W) cm, high mask (H, W) in [0, 1], albedo (H, W, 3)."""
    undulation = fractal(rng, shape, 8 * k, 5 * k, 2)
    height = p["undulation_cm"] * undulation
    # Creases across the trunk (zero-sets of a field that changes fast along it), in patches.
    across = np.abs(value_noise(rng, shape, 0.6 * k, 4.0 * k))
    patches = smoothstep(value_noise(rng, shape, 4.0 * k, 3.0 * k) + 0.2)
    height -= p["crease_cm"] * (1.0 - smoothstep(across / 0.12)) * patches
    height += 0.012 * value_noise(rng, shape, 0.15 * k, 0.15 * k)
    outline, slit = dashes(rng, shape, k, p["lenticels_per_cm2"], p["lenticel_length_cm"], p["lenticel_width_cm"])
    rim = cv2.GaussianBlur(outline, (0, 0), max(0.06 * k, 0.5))
    height += p["lenticel_height_cm"] * (rim - 1.3 * slit)
    high = smoothstep(0.5 + 0.35 * undulation)
    # Colour: beech grey to cherry red-brown, bands across the trunk, pale lenticels, dark slits.
    beech = np.array([0.30, 0.31, 0.32], np.float32)
    cherry = np.array([0.10, 0.12, 0.22], np.float32)
    cherry_share = min(p["cherry"], 1.0)
    base = beech + cherry_share * (cherry - beech)
    bands = 1.0 + 0.25 * min(p["banding"], 1.0) * value_noise(rng, shape, 1.2 * k, 40.0 * k)
    mottle = np.exp(0.12 * fractal(rng, shape, 1.5 * k, 1.0 * k, 3))
    albedo = base * (bands * mottle)[..., None]
    lenticel_colour = np.array([0.16, 0.24, 0.33], np.float32) * (0.6 + 0.4 * cherry_share)
    slit_colour = np.array([0.03, 0.035, 0.045], np.float32)
    albedo += outline[..., None] * (lenticel_colour - albedo)
    albedo += slit[..., None] * (slit_colour - albedo)
    return height, high, albedo


def _birch(rng: np.random.Generator, shape: tuple[int, int], k: float, p: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Peeling papery birch bark. -> height (H, W) cm, paper mask (H, W) in [0, 1], albedo (H, W, 3)."""
    labels, n = voronoi_labels(rng, shape, p["strip_width_cm"] * k, p["strip_length_cm"] * k, p["jag_cm"] * k, 0.5 * k)
    edge_cm = distance_to(cell_edges(labels)) / k
    peeled = (rng.uniform(0, 1, n) < p["peel"])[labels]
    # A peeled strip has torn along one of its long sides (across the trunk) and its paper has
    # rolled back from there to a front line: inner bark between the tear and the front, a roll of
    # radius curl_cm on the front, paper beyond. toward_tear: cm from the strip's middle line
    # towards its torn side.
    xs = np.broadcast_to(np.arange(shape[1], dtype=np.float32)[None, :], shape)
    side = rng.choice(np.array([-1.0, 1.0], np.float32), n)[labels]
    toward_tear = side * (xs - label_centres_x(labels, n)[labels]) / k
    half = 0.5 * p["strip_width_cm"]
    front = half * (1.0 - (rng.uniform(0.25, 1.2, n).astype(np.float32))[labels])
    front = front + 0.25 * half * value_noise(rng, shape, 1.0 * k, 1.5 * k)
    curl = p["curl_cm"] * (1.0 + 0.3 * value_noise(rng, shape, 2 * k, 2 * k))
    t = (toward_tear - front) / np.maximum(curl, 0.03)
    roll = np.sqrt(np.clip(1.0 - t * t, 0.0, 1.0)) * peeled * smoothstep(edge_cm / 0.1)
    exposed = (peeled & (t > 0.0)).astype(np.float32)
    paper = 1.0 - exposed
    height = 0.05 * fractal(rng, shape, 4 * k, 3 * k, 2) - 0.04 * exposed + p["curl_height_cm"] * roll
    height -= 0.03 * (edge_cm < 0.05) * (1.0 - exposed)  # hairline tears between intact strips
    height += 0.008 * value_noise(rng, shape, 0.12 * k, 0.12 * k)
    outline, _ = dashes(rng, shape, k, p["lenticels_per_cm2"], p["lenticel_length_cm"], 0.07)
    height -= 0.02 * outline * paper
    dark = coverage_mask(fractal(rng, shape, 1.2 * k, 2.5 * k, 3), p["dark_patches"], softness=0.25)
    height += 0.25 * dark * fractal(rng, shape, 0.4 * k, 0.3 * k, 2)
    # Colour: white to cream paper, orange-brown inner bark, paler roll, dark dashes and patches.
    white = np.array([0.56, 0.59, 0.60], np.float32)
    cream = np.array([0.42, 0.52, 0.58], np.float32)
    paper_colour = (white + min(p["cream"], 1.0) * (cream - white)) * np.exp(0.08 * fractal(rng, shape, 2 * k, 1.5 * k, 3))[..., None]
    inner_colour = np.array([0.10, 0.22, 0.40], np.float32) * np.exp(0.15 * value_noise(rng, shape, 1.0 * k, 1.0 * k))[..., None]
    roll_colour = np.array([0.33, 0.40, 0.48], np.float32)
    albedo = exposed[..., None] * inner_colour + paper[..., None] * paper_colour
    albedo += np.clip(roll * 1.5, 0, 1)[..., None] * (roll_colour - albedo)
    albedo += (outline * paper)[..., None] * (np.array([0.04, 0.04, 0.05], np.float32) - albedo)
    albedo += dark[..., None] * (np.array([0.03, 0.035, 0.04], np.float32) - albedo)
    return height, paper * (1.0 - dark), albedo


def _blocky(rng: np.random.Generator, shape: tuple[int, int], k: float, p: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Deep blocky ridges. -> height (H, W) cm, block-top mask (H, W) in [0, 1], albedo (H, W, 3)."""
    labels, n = voronoi_labels(rng, shape, p["block_length_cm"] * k, p["block_width_cm"] * k, p["jag_cm"] * k, 1.0 * k)
    edge_cm = distance_to(cell_edges(labels)) / k
    width = p["furrow_width_cm"] * (1.0 + 0.3 * value_noise(rng, shape, 3 * k, 3 * k))
    furrow = np.clip(1.0 - edge_cm / np.maximum(width, 0.1), 0.0, 1.0)  # 1 at the furrow bottom, V-shaped
    depth = p["furrow_depth_cm"]
    top = 1.0 - furrow
    height = -depth * furrow ** 0.9
    height += p["dome_cm"] * smoothstep(edge_cm / (0.5 * p["block_width_cm"]))
    # Each block at its own level and tilted along the trunk about its centre.
    xs = np.broadcast_to(np.arange(shape[1], dtype=np.float32)[None, :], shape)
    centre_x = label_centres_x(labels, n)
    level = rng.uniform(-1, 1, n).astype(np.float32)[labels]
    slope = rng.uniform(-1, 1, n).astype(np.float32)[labels]
    along = np.clip((xs - centre_x[labels]) / (0.5 * p["block_length_cm"] * k), -1.5, 1.5)
    height += p["tilt_cm"] * (level + slope * along) * top
    height += p["roughness"] * depth * fractal(rng, shape, 0.5 * k, 0.4 * k, 3) * top
    fissure = 1.0 - smoothstep(np.abs(value_noise(rng, shape, 3.0 * k, 0.35 * k)) / 0.08)
    height -= 0.4 * p["fissures"] * fissure * top
    height += 0.05 * depth * value_noise(rng, shape, 1.5 * k, 0.15 * k) * furrow
    # Colour: weathered grey block tops, brown walls, reddish inner bark at the furrow bottoms.
    top_colour = np.array([0.15, 0.17, 0.19], np.float32)
    wall_colour = np.array([0.06, 0.09, 0.13], np.float32)
    bottom_colour = np.array([0.05, 0.08, 0.16], np.float32)
    weather = smoothstep(0.5 + 0.5 * fractal(rng, shape, 2 * k, 1.5 * k, 2))[..., None]
    f = furrow[..., None]
    albedo = (1 - f) * (top_colour * (0.8 + 0.4 * weather)) + f * (wall_colour + f * (bottom_colour - wall_colour))
    albedo *= (1.0 - 0.5 * (fissure * top))[..., None]
    return height, top, albedo


# The relief of each family: (rng, shape, px per cm, params) -> height (H, W) cm, high mask, albedo.
RELIEFS = {"elm": _elm, "redpine": _redpine, "lenticel": _lenticel, "birch": _birch, "blocky": _blocky}


def make_relief(family: str, params: dict, shape: tuple[int, int], px_per_cm: float,
                 rng: np.random.Generator) -> BarkRelief:
    """Render the relief and albedo of one surface on an (H, W) grid of R pixels."""
    k = float(px_per_cm)
    if family not in RELIEFS:
        raise ValueError(f"unknown bark family {family!r}; expected one of {FAMILIES}")
    if "relief_scale" in params:  # lengths and depths of the whole relief scaled together
        scale = float(params["relief_scale"])
        height, high, albedo = RELIEFS[family](rng, shape, k * scale, params)
        height = height * scale
    else:
        height, high, albedo = RELIEFS[family](rng, shape, k, params)
    # Large-scale albedo variation, tint and brightness of this surface.
    albedo = albedo * np.exp(0.22 * fractal(rng, shape, 5 * k, 5 * k, 3))[..., None]
    albedo *= np.exp(0.08 * value_noise(rng, shape, 0.3 * k, 0.3 * k))[..., None]
    tint = params["tint"]
    albedo *= np.array([1.0 - 0.1 * tint, 1.0, 1.0 + 0.1 * tint], np.float32) * params["brightness"]
    gloss = np.full(shape, 0.06, np.float32)
    # Lichen on high parts (pale grey-green crusts), moss in low parts (green), wet dark patches.
    lichen_field = fractal(rng, shape, 2.5 * k, 2.0 * k, 3) + 0.8 * high
    lichen = coverage_mask(lichen_field, params["lichen"]) * np.clip(0.4 + high, 0, 1)
    lichen_colour = np.array([0.26, 0.33, 0.30], np.float32)
    lichen *= 0.6 + 0.4 * smoothstep(value_noise(rng, shape, 0.3 * k, 0.3 * k) + 0.5)
    albedo += lichen[..., None] * (lichen_colour - albedo)
    moss_field = fractal(rng, shape, 4 * k, 2.5 * k, 3) + 1.2 * (1.0 - high)
    moss = coverage_mask(moss_field, params["moss"])
    moss_colour = np.array([0.04, 0.10, 0.07], np.float32)
    albedo += moss[..., None] * (moss_colour * (0.7 + 0.6 * high[..., None]) - albedo)
    wet = coverage_mask(fractal(rng, shape, 8 * k, 5 * k, 2), params["wet"], softness=0.8)
    albedo *= (1.0 - 0.45 * wet)[..., None]
    gloss += 0.25 * wet
    return BarkRelief(height=(height * k).astype(np.float32), albedo=albedo.astype(np.float32),
                   gloss=gloss, high=high.astype(np.float32))
