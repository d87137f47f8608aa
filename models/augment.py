"""Online jitter of training patches: each patch of a batch independently (thesis §2.7).

Small rotation and zoom, gaussian blur, gamma, contrast, brightness and sensor noise — the
"colour" of the thesis is brightness / contrast / gamma here since the patches are grey; a random
half turn only when the data's patches are structure-oriented (an axis without a direction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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


def jitter_for(patches: dict) -> Jitter:
    """The jitter for the data's patches: a half turn only for structure-oriented ones."""
    if patches.get("mode") == "oriented" and patches.get("orientation") == "structure":
        return Jitter()
    return Jitter(half_turn_probability=0.0)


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
    noise = uniform(0, jitter.noise_sigma)[:, None, None, None]
    x = x + noise * torch.randn(x.shape, generator=gen).to(device)
    return x.clamp(0, 255)

