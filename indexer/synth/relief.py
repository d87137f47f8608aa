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

On top of both: lichen on the high parts, moss in the low parts, wet (dark, glossy) patches.
"""

from __future__ import annotations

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


def distance_to(mask: np.ndarray) -> np.ndarray:
    """Euclidean distance (pixels) of every pixel to the nearest True pixel of mask (H, W)."""
    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)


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


def make_relief(family: str, params: dict, shape: tuple[int, int], px_per_cm: float,
                 rng: np.random.Generator) -> BarkRelief:
    """Render the relief and albedo of one surface on an (H, W) grid of R pixels."""
    k = float(px_per_cm)
    if family == "elm":
        height, high, albedo = _elm(rng, shape, k, params)
    elif family == "redpine":
        height, high, albedo = _redpine(rng, shape, k, params)
    else:
        raise ValueError(f"unknown bark family {family!r}; expected one of {FAMILIES}")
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
