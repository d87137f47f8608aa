"""Bar chart of the detector's repeatability per light group and detector choice, from the
`--json` files of benchmarks/correspondences.py laid out as FOLDER/<forest>/<choice>.json.

Light groups, whatever the forest: "same light" (every "<condition>, same light" pair: two poses
under one lamp placement), "lamp moved" ("standard"), "harsh", "random", and "cross-condition"
(every "a × b" pair); a bar is the pooled repeatability (repeatable / the fewer keypoints) of a
forest's pairs in that group. It also prints the figures as a markdown table, with SIFT's
correct / repeatable beside each repeatability, and a table of SIFT's correct matches a pair.

    python benchmarks/detector_repeatability_plot.py FOLDER --forests standard,harsh,mixed \
        --choices none,clahe-2-8 --out docs/eval/detector_repeatability.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

GROUPS = ("same light", "lamp moved", "harsh", "random", "cross-condition")


def group_of(light_group: str) -> str | None:
    """The chart's group of a correspondences.py light group ("all" and "unknown" -> None)."""
    if light_group.endswith(", same light"):
        return "same light"
    if " × " in light_group:
        return "cross-condition"
    return {"standard": "lamp moved", "harsh": "harsh", "random": "random"}.get(light_group)


def repeatability_by_group(figures: dict, descriptor: str = "sift") -> dict[str, tuple[float, float, int]]:
    """{chart group: (repeatability, descriptor's correct / repeatable, pairs)} of one
    correspondences.py JSON, its light groups pooled by pair count."""
    sums: dict[str, list[float]] = {}
    for name, entry in figures.get("light_groups", {}).items():
        group = group_of(name)
        if group is None:
            continue
        acc = sums.setdefault(group, [0.0, 0.0, 0])
        acc[0] += entry["repeatability"] * entry["pairs"]
        acc[1] += entry["descriptors"][descriptor]["correct_of_repeatable"] * entry["pairs"]
        acc[2] += entry["pairs"]
    return {g: (r / max(n, 1), c / max(n, 1), int(n)) for g, (r, c, n) in sums.items()}


def markdown_table(folder: Path, forests: list[str], choices: list[str]) -> str:
    """One row per forest and choice: keypoints a photo, then repeatability (SIFT correct /
    repeatable) per light group."""
    lines = ["| forest | choice | keypoints | " + " | ".join(GROUPS) + " |", "|---" * (3 + len(GROUPS)) + "|"]
    for forest in forests:
        for choice in choices:
            path = folder / forest / f"{choice}.json"
            if not path.is_file():
                continue
            figures = json.loads(path.read_text())
            groups = repeatability_by_group(figures)
            cells = [f"{groups[g][0]:.3f} ({groups[g][1]:.3f})" if g in groups else "—" for g in GROUPS]
            lines.append(f"| {forest} | {choice} | {figures['keypoints_per_photo']:.0f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def matches_table(folder: Path, forests: list[str], choices: list[str], descriptor: str = "sift") -> str:
    """One row per choice: per forest, over all its pairs, repeatable keypoints a pair, the
    descriptor's correct mutual matches a pair and the correct matches GV keeps a pair."""
    lines = ["| choice | " + " | ".join(f"{f}: repeatable / correct / GV correct" for f in forests) + " |",
             "|---" * (1 + len(forests)) + "|"]
    for choice in choices:
        cells = []
        for forest in forests:
            path = folder / forest / f"{choice}.json"
            entry = json.loads(path.read_text())["descriptors"][descriptor] if path.is_file() else None
            cells.append("—" if entry is None else
                         f"{entry['repeatable']:.1f} / {entry['correct']:.1f} / {entry['gv_correct']:.1f}")
        lines.append(f"| {choice} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("--forests", default="standard,harsh,mixed")
    parser.add_argument("--choices", required=True, help="comma-separated choice labels (file names)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    forests, choices = args.forests.split(","), args.choices.split(",")
    columns = [(f, g) for f in forests for g in GROUPS]
    values = np.full((len(choices), len(columns)), np.nan)
    for ci, choice in enumerate(choices):
        for forest in forests:
            path = args.folder / forest / f"{choice}.json"
            if not path.is_file():
                continue
            for group, (rep, _, _) in repeatability_by_group(json.loads(path.read_text())).items():
                values[ci, columns.index((forest, group))] = rep
    present = [j for j in range(len(columns)) if np.isfinite(values[:, j]).any()]
    fig, ax = plt.subplots(figsize=(min(14.0, 3.0 + 1.4 * len(present)), 4.8))
    width = 0.8 / len(choices)
    colours = plt.get_cmap("tab10" if len(choices) <= 10 else "tab20")
    for ci, choice in enumerate(choices):
        ax.bar(np.arange(len(present)) + (ci - (len(choices) - 1) / 2) * width, values[ci, present], width,
               label=choice, color=colours(ci))
    ax.set_xticks(np.arange(len(present)))
    ax.set_xticklabels([f"{columns[j][0]}\n{columns[j][1]}" for j in present], fontsize=8)
    ax.set_ylabel("repeatability (3 px)")
    ax.set_ylim(0, 1)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), title="detector choice", title_fontsize=8)
    ax.set_title("Keypoints repeated within 3 px between two photos of a surface, per light group")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(markdown_table(args.folder, forests, choices))
    print()
    print(matches_table(args.folder, forests, choices))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
