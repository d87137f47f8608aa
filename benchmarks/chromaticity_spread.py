"""How far the red chromaticity of one photo of bark spreads, against another's: the case for
stretching each photo between its own percentiles (`indexer.core.channels`).

    .venv/bin/python benchmarks/chromaticity_spread.py --gallery G [--role validation]

G is a registry gallery (`indexer.pipeline.registry_gallery`). For every photo of the role's
surfaces: the spread of R / (R + G + B) between its 1st and 99th percentiles (the stretch's
ends). One line per family and one for all, `chromaticity_spread family=F photos=N min=..
median=.. max=.. fixed_levels_min=..`, where fixed_levels_min is the grey levels the least
spread photo would keep under one fixed mapping of the widest photo's range onto 0–255.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import registry  # noqa: E402  (the registry benchmark's machine line)

from indexer.core.channels import STRETCH_PERCENTILES  # noqa: E402
from indexer.pipeline.registry_gallery import load_plan, photo_path, surface_entry  # noqa: E402


def spread(path: Path) -> tuple[float, float]:
    """(low, high) percentiles of the photo's red chromaticity."""
    rgb = cv2.imread(str(path), cv2.IMREAD_COLOR).astype(np.float32) + 1.0
    low, high = np.percentile(rgb[:, :, 2] / rgb.sum(axis=2), STRETCH_PERCENTILES)
    return float(low), float(high)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--gallery", type=Path, required=True)
    parser.add_argument("--role", default="validation", choices=("validation", "filler"))
    args = parser.parse_args(argv)
    ends: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for index in load_plan(args.gallery).role_ranges()[args.role]:
        entry = surface_entry(args.gallery, index)
        for shot in entry["enrolled"] + entry["queries"]:
            ends[entry["family"]].append(spread(photo_path(args.gallery, index, shot)))
    every = [e for family in ends.values() for e in family]
    widest = max(h for _, h in every) - min(lo for lo, _ in every)
    print("chromaticity_spread machine", registry.machine(), flush=True)
    for family, got in sorted(ends.items()) + [("all", every)]:
        spreads = np.array([h - lo for lo, h in got])
        print(f"chromaticity_spread family={family} photos={len(got)} min={spreads.min():.3f} "
              f"median={np.median(spreads):.3f} max={spreads.max():.3f} "
              f"fixed_levels_min={spreads.min() / widest * 255:.0f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
