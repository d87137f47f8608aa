"""Online jitter of training patches: each patch of a batch independently (thesis §2.7).

Small rotation and zoom, gaussian blur, gamma, contrast, brightness and sensor noise — the
"colour" of the thesis is brightness / contrast / gamma here since the patches are grey; a random
half turn only when the data's patches are structure-oriented (an axis without a direction).

`--jitter appearance` (`APPEARANCE`) randomises the look of a patch further, for bark from a
renderer or camera that training never saw: a shading gradient across the patch (a lamp's fall-off
or the trunk's curvature), signal-dependent shot noise, JPEG block quantisation on a grid that
does not line up with the patch, and wider blur / gamma / contrast / noise ranges. A profile that
leaves a component at 0 draws no random numbers for it, so the standard profile's random stream —
and with it every saved run's `--resume` — is unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch.nn import functional as F


@dataclass(frozen=True)
class Jitter:
    """Ranges of the random changes `augment_patches` applies, one draw per patch."""

    rotation_deg: float = 10.0
    # Structure-oriented patches take an axis, defined modulo 180°: a random half turn teaches the
    # descriptor that ambiguity (indexer.core.patches.structure_oriented). `jitter_for` sets it to 0 for
    # keypoint-oriented patches, whose angle has a direction.
    half_turn_probability: float = 0.5
    zoom: float = 0.1            # scale in [1 − zoom, 1 + zoom]
    blur_probability: float = 0.5
    blur_sigma: tuple[float, float] = (0.3, 1.5)
    gamma: float = 1.5           # gamma in [1/gamma, gamma], log-uniform
    contrast: tuple[float, float] = (0.6, 1.4)
    brightness: float = 40.0     # added in [−b, b] grey levels
    noise_sigma: float = 6.0     # gaussian noise sigma in [0, noise_sigma] grey levels
    # Appearance randomisation (0 = off; `APPEARANCE` switches them on).
    shading: float = 0.0         # brightness × (1 + s·ramp), ramp in [-1, 1] across the patch, s in [0, shading]
    shot_noise: float = 0.0      # noise sigma up to shot_noise · sqrt(grey level): photon noise
    jpeg_probability: float = 0.0
    jpeg_quality: tuple[float, float] = (35.0, 95.0)


# The jitter profiles `barkid train --jitter` names.
STANDARD = Jitter()
APPEARANCE = Jitter(blur_probability=0.6, blur_sigma=(0.3, 2.2), gamma=2.0, contrast=(0.45, 1.6),
                    brightness=50.0, noise_sigma=10.0, shading=0.6, shot_noise=0.8, jpeg_probability=0.5)
PROFILES = {"standard": STANDARD, "appearance": APPEARANCE}


def jitter_for(patches: dict, profile: str = "standard") -> Jitter:
    """The jitter profile `profile` for the data's patches: a half turn only for
    structure-oriented ones."""
    if profile not in PROFILES:
        raise ValueError(f"unknown jitter profile {profile!r}; expected one of {', '.join(PROFILES)}")
    if patches.get("mode") == "oriented" and patches.get("orientation") == "structure":
        return PROFILES[profile]
    return replace(PROFILES[profile], half_turn_probability=0.0)


# The JPEG standard's luminance quantisation table (ITU-T T.81 Annex K), quality 50.
_JPEG_LUMA = torch.tensor([
    [16, 11, 10, 16, 24, 40, 51, 61], [12, 12, 14, 19, 26, 58, 60, 55],
    [14, 13, 16, 24, 40, 57, 69, 56], [14, 17, 22, 29, 51, 87, 80, 62],
    [18, 22, 37, 56, 68, 109, 103, 77], [24, 35, 55, 64, 81, 104, 113, 92],
    [49, 64, 78, 87, 103, 121, 120, 101], [72, 92, 95, 98, 112, 100, 103, 99]], dtype=torch.float32)


def _dct_matrix() -> torch.Tensor:
    """Orthonormal 8-point DCT-II matrix (8, 8): coefficients = D @ block @ D.T."""
    k = torch.arange(8, dtype=torch.float32)[:, None]
    n = torch.arange(8, dtype=torch.float32)[None, :]
    d = torch.cos(math.pi * (2 * n + 1) * k / 16) * math.sqrt(2 / 8)
    d[0] /= math.sqrt(2)
    return d


def jpeg_quantise(x: torch.Tensor, quality: torch.Tensor, offset: tuple[int, int]) -> torch.Tensor:
    """The luminance loss of a JPEG at `quality` (B,) in 1–100: 8 × 8 block DCT, each coefficient
    rounded to the standard table scaled as libjpeg scales it, with the block grid shifted by
    `offset` pixels (a patch is cut anywhere in a photo). x (B, 1, H, W) 0–255, H, W multiples of 8
    → same shape."""
    b, _, h, w = x.shape
    dy, dx = offset
    shifted = torch.roll(x, shifts=(dy, dx), dims=(2, 3)) - 128.0
    blocks = shifted.reshape(b, h // 8, 8, w // 8, 8).permute(0, 1, 3, 2, 4)  # (B, h/8, w/8, 8, 8)
    d = _dct_matrix().to(x.device)
    scale = torch.where(quality < 50, 5000.0 / quality, 200.0 - 2.0 * quality) / 100.0  # libjpeg's
    table = (_JPEG_LUMA.to(x.device)[None] * scale[:, None, None]).clamp_min(1.0)[:, None, None]  # (B, 1, 1, 8, 8)
    coefficients = d @ blocks @ d.T
    restored = d.T @ (torch.round(coefficients / table) * table) @ d
    out = restored.permute(0, 1, 3, 2, 4).reshape(b, 1, h, w) + 128.0
    return torch.roll(out, shifts=(-dy, -dx), dims=(2, 3))


def augment_patches(x: torch.Tensor, gen: torch.Generator, jitter: Jitter = Jitter()) -> torch.Tensor:
    """Independent random jitter of each patch. x (B, 1, 64, 64) float 0–255 → same shape, 0–255.

    All random numbers come from `gen` (a CPU generator) so that a run is reproducible and
    resumable whatever the device.
    """
    b, device = x.shape[0], x.device

    def uniform(low: float, high: float, *shape: int) -> torch.Tensor:
        return (low + (high - low) * torch.rand(shape or (b,), generator=gen)).to(device)

    angle = uniform(-jitter.rotation_deg, jitter.rotation_deg) * math.pi / 180
    angle = angle + math.pi * (uniform(0, 1) < jitter.half_turn_probability).float()
    zoom = uniform(1 - jitter.zoom, 1 + jitter.zoom)
    cos, sin = torch.cos(angle) / zoom, torch.sin(angle) / zoom
    zeros = torch.zeros_like(cos)
    theta = torch.stack([torch.stack([cos, -sin, zeros], 1), torch.stack([sin, cos, zeros], 1)], 1)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)

    blurred = uniform(0, 1) < jitter.blur_probability
    sigma = uniform(*jitter.blur_sigma).clamp_min(1e-3)
    radius = 3
    taps = torch.arange(-radius, radius + 1, dtype=torch.float32, device=device)
    kernel = torch.exp(-0.5 * (taps[None] / sigma[:, None]) ** 2)
    kernel = kernel / kernel.sum(1, keepdim=True)
    identity = (taps == 0).float()[None].expand(b, -1)
    kernel = torch.where(blurred[:, None], kernel, identity)  # (B, 7)
    padded = F.pad(x.transpose(0, 1), (radius, radius, radius, radius), mode="reflect")  # (1, B, H+6, W+6)
    x = F.conv2d(padded, kernel[:, None, None, :], groups=b)
    x = F.conv2d(x, kernel[:, None, :, None], groups=b).transpose(0, 1)

    log_gamma = math.log(jitter.gamma)
    gamma = torch.exp(uniform(-log_gamma, log_gamma))[:, None, None, None]
    x = 255.0 * (x.clamp(0, 255) / 255.0) ** gamma
    contrast = uniform(*jitter.contrast)[:, None, None, None]
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = mean + (x - mean) * contrast
    x = x + uniform(-jitter.brightness, jitter.brightness)[:, None, None, None]
    if jitter.shading > 0:
        x = _shade(x, uniform, jitter.shading)
    noise = uniform(0, jitter.noise_sigma)[:, None, None, None]
    x = x + noise * torch.randn(x.shape, generator=gen).to(device)
    if jitter.shot_noise > 0:
        shot = uniform(0, jitter.shot_noise)[:, None, None, None]
        x = x + shot * x.clamp_min(0).sqrt() * torch.randn(x.shape, generator=gen).to(device)
    if jitter.jpeg_probability > 0:
        compressed = uniform(0, 1) < jitter.jpeg_probability
        quality = uniform(*jitter.jpeg_quality)
        offset = tuple(int(v) for v in torch.randint(0, 8, (2,), generator=gen))
        x = torch.where(compressed[:, None, None, None], jpeg_quantise(x.clamp(0, 255), quality, offset), x)
    return x.clamp(0, 255)


def _shade(x: torch.Tensor, uniform, strength: float) -> torch.Tensor:
    """A linear shading gradient across each patch, in a random direction: x (B, 1, H, W) times
    (1 + s · ramp), ramp in [-1, 1] from one side to the other, s in [0, strength]."""
    b, _, h, w = x.shape
    direction = uniform(0, 2 * math.pi)
    s = uniform(0, strength)
    ys = torch.linspace(-1, 1, h, device=x.device)[None, :, None]
    xs = torch.linspace(-1, 1, w, device=x.device)[None, None, :]
    ramp = (xs * torch.cos(direction)[:, None, None] + ys * torch.sin(direction)[:, None, None]) / math.sqrt(2)
    return x * (1 + s[:, None, None] * ramp)[:, None]

