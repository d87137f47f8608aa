"""The levers of one `benchmarks/field_photos.py run` side by side: right tree per condition and
strength, never-enrolled answered novel, the client p50 of known queries against the served
lever's and, within each service, of never-enrolled queries against known ones (the second look's
cost, whatever the load did between services), as a Markdown table and a bar chart.

    .venv/bin/python benchmarks/field_photos.py levers WORK/result-sift-*.json --out docs/eval/field_photos_levers.png

Single photos only (the pairs have their own table in `report`); the times are ratios within one
run, each lever's service having run on the same machine one after the other.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from benchmarks.figures import save_figure


def lever_rows(results: list[Path]) -> list[dict]:
    """Per lever (in the order given): its name and per (condition, strength) (right, known queries)."""
    out = []
    for path in results:
        for run in json.loads(path.read_text())["runs"]:
            rows = [r for r in run["rows"] if len(r["files"]) == 1]
            cells: dict[tuple[str, float], list[int]] = {}
            for r in rows:
                if r["tree"] is not None:
                    cell = cells.setdefault((r["condition"], r["strength"]), [0, 0])
                    cell[0] += r["outcome"] == "right"
                    cell[1] += 1
            novel = [r for r in rows if r["tree"] is None]
            out.append({"lever": run["lever"] or run["tag"] or "served", "cells": cells,
                        "novel": (sum(r["outcome"] == "novel" for r in novel), len(novel)),
                        "known_ms": float(np.median([r["wall_s"] for r in rows if r["tree"] is not None])) * 1e3,
                        "novel_ms": float(np.median([r["wall_s"] for r in novel])) * 1e3 if novel else float("nan")})
    return out


def table(levers: list[dict]) -> str:
    """Markdown: a row per condition and strength, a column per lever (right / queries)."""
    keys = sorted({k for lever in levers for k in lever["cells"]})
    base = next((lever for lever in levers if lever["lever"] == "served"), levers[0])
    lines = ["| condition | " + " | ".join(lever["lever"] for lever in levers) + " |",
             "|---|" + "---|" * len(levers)]
    for key in keys:
        label = key[0] if key[0] == "as rendered" else f"{key[0]} {key[1]:g}°"
        cells = [lever["cells"].get(key, [0, 0]) for lever in levers]
        lines.append(f"| {label} | " + " | ".join(f"{a / max(1, b):.3f} ({a}/{b})" for a, b in cells) + " |")
    lines.append("| never-enrolled novel | " + " | ".join(f"{a}/{b}" for a, b in (x["novel"] for x in levers)) + " |")
    lines.append("| p50 known, × served | " + " | ".join(f"{x['known_ms'] / base['known_ms']:.2f}" for x in levers) + " |")
    # Within one service, so that a change of the machine's load between services cancels out.
    lines.append("| p50 never-enrolled ÷ p50 known | " + " | ".join(f"{x['novel_ms'] / x['known_ms']:.2f}"
                                                                    for x in levers) + " |")
    return "\n".join(lines)


def chart(levers: list[dict], out: Path) -> Path:
    """Grouped bars: right tree per condition and strength, one bar per lever."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({k for lever in levers for k in lever["cells"]})
    width = 0.8 / len(levers)
    fig, ax = plt.subplots(figsize=(max(8, 1.3 * len(keys)) + 2.5, 4.2))
    for i, lever in enumerate(levers):
        values = [lever["cells"].get(k, [0, 1])[0] / max(1, lever["cells"].get(k, [0, 1])[1]) for k in keys]
        ax.bar(np.arange(len(keys)) + i * width - 0.4 + width / 2, values, width, label=lever["lever"])
    ax.axhline(0.95, color="black", lw=0.8, ls="--")
    ax.axhline(0.90, color="grey", lw=0.8, ls=":")
    ax.set_xticks(np.arange(len(keys)),
                  [k[0] if k[0] == "as rendered" else f"{k[0]} {k[1]:g}°" for k in keys], rotation=20)
    ax.set_ylim(0.4, 1.02)
    ax.set_ylabel("right tree")
    ax.set_title("Turned photos through the service, per lever (dashed: 0.95 target at 35°, dotted: 0.90 at 50°)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return save_figure(fig, out)


def write(results: list[Path], out: Path) -> None:
    levers = lever_rows(results)
    print(table(levers))
    print(f"chart: {chart(levers, out)}")
