"""Shared fixtures of the models tests: a tiny Bark-Aligned folder and one SqueezeBark export."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

SURFACES = {
    "train": ["EL-tree-1_frame-1", "EL-tree-2_frame-1", "RP-tree-1_frame-1"],
    "validation": ["EL-tree-3_frame-1", "RP-tree-2_frame-1"],
    "test": ["RP-tree-3_frame-1"],
}


def write_bark_aligned(root: Path, points_per_surface: int = 12, photos: int = 12, seed: int = 0) -> Path:
    """A tiny Bark-Aligned folder: per point a smooth random texture seen 12 times with changes
    of brightness, contrast and noise (like one point under 12 photos). Returns root."""
    rng = np.random.default_rng(seed)
    (root / "BarkAligned").mkdir(parents=True)
    all_ids = [s for ids in SURFACES.values() for s in ids]
    for surface in all_ids:
        coarse = rng.random((points_per_surface, 1, 8, 8)).astype(np.float32)
        base = np.kron(coarse, np.ones((1, 1, 8, 8), np.float32))  # (n, 1, 64, 64) blocky texture
        gain = rng.uniform(0.5, 1.2, (points_per_surface, photos, 1, 1)).astype(np.float32)
        offset = rng.uniform(0, 80, (points_per_surface, photos, 1, 1)).astype(np.float32)
        noise = rng.normal(0, 8, (points_per_surface, photos, 64, 64)).astype(np.float32)
        patches = np.clip(base * 170 * gain + offset + noise, 0, 255).astype(np.uint8)
        np.save(root / "BarkAligned" / f"{surface}.npy", patches)
    splits = dict(SURFACES)
    splits["by_family"] = {"elm": [s for s in all_ids if s.startswith("EL")],
                           "redpine": [s for s in all_ids if s.startswith("RP")]}
    (root / "splits.json").write_text(json.dumps(splits))
    return root


@pytest.fixture(scope="session")
def bark_aligned(tmp_path_factory) -> Path:
    return write_bark_aligned(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="session")
def squeezebark_export(tmp_path_factory, bark_aligned) -> tuple[Path, dict]:
    """An untrained SqueezeBark exported once (fp32 + int8) for the export and runtime tests."""
    import torch

    from models.export import export_network
    from models.networks import build_network

    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("export")
    report = export_network(build_network("squeezebark"), out, name="squeezebark",
                            calibration_data=bark_aligned, calibration_patches=64)
    return out, report
