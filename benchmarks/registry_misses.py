"""The registry's misses as they look: each missed query beside its surface's enrolled photo.

    .venv/bin/python benchmarks/registry_misses.py RESULT.json --gallery G --out PNG [--per-family 2]

RESULT is a `benchmarks/registry.py measure` JSON (its ``misses``), G its gallery. One row a miss,
at most `--per-family` of each (family, light) in the order the misses were recorded: the enrolled
front-lit photo on the left, the query on the right, titled with its family, light, outcome and
its own tree's score when that was among the two best answers (else "not in the two best").
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parent))

from figures import save_figure  # noqa: E402

from indexer.pipeline.registry_gallery import photo_path  # noqa: E402


def chosen_misses(result: dict, gallery: Path, per_family: int) -> list[dict]:
    """The misses to draw: (query, surface, family, light, own score or None), `per_family` of each
    (family, light)."""
    out, seen = [], {}
    for miss in result["misses"]:
        surface, name = miss["query"].split("/")[1:3]
        entry = json.loads((gallery / "photos" / surface / "surface.json").read_text())
        light = name.split("-")[0]
        key = (entry["family"], light)
        if seen.get(key, 0) >= per_family:
            continue
        seen[key] = seen.get(key, 0) + 1
        own = dict((tree, score) for tree, score in miss["best"]).get(surface)
        out.append({"query": gallery / miss["query"], "enrolled": photo_path(gallery, entry["index"], entry["enrolled"][0]),
                    "family": entry["family"], "light": light, "outcome": miss["outcome"], "own": own})
    return out


def draw(misses: list[dict], threshold: float, out: Path) -> Path:
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(len(misses), 2, figsize=(9, 1.55 * len(misses)), squeeze=False)
    for row, miss in zip(axes, misses):
        for axis, path, title in ((row[0], miss["enrolled"], "enrolled: standard front light"),
                                  (row[1], miss["query"], f"query: {miss['family']}, {miss['light']} side light — "
                                   f"{miss['outcome']}, own tree " + (f"{miss['own']:g}" if miss["own"] is not None
                                                                       else "not in the two best")
                                   + f" (threshold {threshold:.1f})")):
            axis.imshow(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB))
            axis.set_title(title, fontsize=8)
            axis.axis("off")
    return save_figure(figure, out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("result", type=Path)
    parser.add_argument("--gallery", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--per-family", type=int, default=2)
    args = parser.parse_args(argv)
    result = json.loads(args.result.read_text())
    misses = chosen_misses(result, args.gallery, args.per_family)
    print(draw(misses, result["threshold"], args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
