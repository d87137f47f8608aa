"""The report of `benchmarks/field_photos.py run`: tables (markdown on stdout), one picture per
condition (the query at its middle strength beside its best match) and the photo checks'
evidence (each measure of the photos identified and of those missed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from benchmarks.field_photos import CONDITIONS, HARDEST, SWEEP, photos_dir, rates, strength_label

MEASURES = ("sharpness", "brightness", "clipped", "keypoints", "coverage")


def single(rows: list[dict]) -> list[dict]:
    return [r for r in rows if len(r["files"]) == 1]


def condition_table(runs: list[dict]) -> list[str]:
    """One row per condition and strength: per descriptor right / ambiguous / never-enrolled novel / p50."""
    names = [r["descriptor"] + (f" ({r['tag']})" if r["tag"] else "") for r in runs]
    head = "| condition | strength | " + " | ".join(f"{n}: right · ambiguous · novel ok · p50 ms" for n in names) + " |"
    lines = [head, "|---|---|" + "---|" * len(runs)]
    for condition, (_, strengths) in CONDITIONS.items():
        for strength in strengths:
            cells = []
            for run in runs:
                rows = [r for r in single(run["rows"]) if r["condition"] == condition and r["strength"] == strength]
                if not rows:
                    cells.append("–")
                    continue
                rt = rates(rows)
                cells.append(f"**{rt['right']:.3f}** · {rt['ambiguous']:.3f} · {rt['novel_ok']:.3f} · "
                             f"{rt['p50_ms']:.0f}")
            lines.append(f"| {condition} | {strength_label(condition, strength)} | " + " | ".join(cells) + " |")
    return lines


def second_photo_table(runs: list[dict]) -> list[str]:
    """The hardest conditions: right tree with one photo, with the second photo too; novel with two."""
    lines = ["| condition | " + " | ".join(f"{r['descriptor']}: right, 1 photo → 2 photos · novel ok (2)"
                                          for r in runs) + " |", "|---|" + "---|" * len(runs)]
    for condition, strength in HARDEST:
        cells = []
        for run in runs:
            one = [r for r in run["rows"] if len(r["files"]) == 1 and (r["condition"], r["strength"]) ==
                   (condition, strength)]
            two = [r for r in run["rows"] if len(r["files"]) == 2 and (r["condition"], r["strength"]) ==
                   (condition, strength)]
            if not one or not two:
                cells.append("–")
                continue
            cells.append(f"{rates(one)['right']:.3f} → **{rates(two)['right']:.3f}** · {rates(two)['novel_ok']:.3f}")
        lines.append(f"| {condition} {strength_label(condition, strength)} | " + " | ".join(cells) + " |")
    return lines


def measure_of(row: dict, name: str) -> float:
    return float(row["photos"][0][name])


def measures_table(run: dict) -> list[str]:
    """Per measure: its range over the queries identified right, and over the known-surface queries
    missed (novel, wrong or ambiguous), and over never-enrolled queries."""
    rows = single(run["rows"])
    right = [r for r in rows if r["outcome"] == "right"]
    missed = [r for r in rows if r["tree"] is not None and r["outcome"] != "right"]
    lines = ["| measure | identified right: min · 1st pct · median | missed: min · median · max |",
             "|---|---|---|"]
    for name in MEASURES:
        a = np.array([measure_of(r, name) for r in right]) if right else np.zeros(1)
        b = np.array([measure_of(r, name) for r in missed]) if missed else np.zeros(1)
        lines.append(f"| {name} | {a.min():.3f} · {np.percentile(a, 1):.3f} · {np.median(a):.3f} | "
                     f"{b.min():.3f} · {np.median(b):.3f} · {b.max():.3f} |")
    return lines


def sweep_table(run: dict) -> list[str]:
    """The sweep beyond a phone's degradations: per level, right tree, and every measure's median
    over its known-surface queries (min over those identified right)."""
    lines = ["| degradation | level | right | " + " | ".join(f"{m}: median (min of right)" for m in MEASURES) + " |",
             "|---|---|---|" + "---|" * len(MEASURES)]
    for condition, strengths in SWEEP.items():
        for strength in strengths:
            rows = [r for r in run["rows"] if (r["condition"], r["strength"]) == (condition, strength)]
            known = [r for r in rows if r["tree"] is not None]
            right = [r for r in known if r["outcome"] == "right"]
            cells = []
            for m in MEASURES:
                low = f"{min(measure_of(r, m) for r in right):.3f}" if right else "–"
                cells.append(f"{np.median([measure_of(r, m) for r in known]):.3f} ({low})")
            lines.append(f"| {condition[6:]} | {strength:g} | {rates(known)['right']:.3f} | " + " | ".join(cells) + " |")
    return lines


def refused(run: dict, limits) -> list[str]:
    """What `limits` (`photo_checks.PhotoLimits`) would refuse: per condition and strength, the
    share of known-surface queries refused that were identified right, and that were missed."""
    from indexer.serving.errors import UnusablePhoto
    from indexer.serving.photo_checks import PhotoMeasures, check_photo

    def is_refused(row: dict) -> bool:
        p = row["photos"][0]
        measures = PhotoMeasures(sharpness=p["sharpness"], brightness=p["brightness"], clipped=p["clipped"],
                                 keypoints=int(p["keypoints"]), coverage=p["coverage"])
        try:
            check_photo(measures, limits, "photo")
        except UnusablePhoto:
            return True
        return False

    rows = [r for r in single(run["rows"]) if r["tree"] is not None]
    lines = ["| condition | strength | refused of right | refused of missed |", "|---|---|---|---|"]
    total_right = total_missed = 0
    levels = [(c, s) for c, (_, ss) in CONDITIONS.items() for s in ss] + [(c, s) for c, ss in SWEEP.items() for s in ss]
    for condition, strength in levels:
        if True:
            group = [r for r in rows if (r["condition"], r["strength"]) == (condition, strength)]
            right = [r for r in group if r["outcome"] == "right"]
            missed = [r for r in group if r["outcome"] != "right"]
            a, b = sum(map(is_refused, right)), sum(map(is_refused, missed))
            total_right, total_missed = total_right + a, total_missed + b
            if a or b:
                lines.append(f"| {condition} | {strength_label(condition, strength)} | {a} of {len(right)} | "
                             f"{b} of {len(missed)} |")
    lines.append(f"| every condition | | {total_right} of {sum(r['outcome'] == 'right' for r in rows)} | "
                 f"{total_missed} of {sum(r['outcome'] != 'right' for r in rows)} |")
    return lines


def pictures(run: dict, work: Path, out: Path) -> list[Path]:
    """Per condition: the query at its middle strength (a known surface, identified right where
    one was) above the enrolled photo it matched best, the verified matches drawn."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for condition, (_, strengths) in CONDITIONS.items():
        strength = strengths[len(strengths) // 2]
        group = [r for r in single(run["rows"]) if r["tree"] is not None
                 and (r["condition"], r["strength"]) == (condition, strength)]
        if not group:
            continue
        row = next((r for r in group if r["outcome"] == "right"), group[0])
        photos = photos_dir(work, run.get("px_scale", 1.0))
        query = cv2.imread(str(photos / row["files"][0]))[:, :, ::-1]
        match = (cv2.imread(str(photos / run["images"][str(row["best_image"])]))[:, :, ::-1]
                 if row["best_image"] is not None else np.zeros_like(query))
        fig, axes = plt.subplots(2, 1, figsize=(7.6, 5.2), dpi=60)
        axes[0].imshow(query)
        axes[0].set_title(f"{condition} {strength_label(condition, strength)}: query ({row['outcome']}, "
                          f"score {row['best_score']:g})", fontsize=9)
        axes[1].imshow(match)
        axes[1].set_title(f"its best match, enrolled square-on ({row['best_tree']})", fontsize=9)
        for ax in axes:
            ax.axis("off")
        from matplotlib.patches import ConnectionPatch

        for m in row["matches"][:60]:
            fig.add_artist(ConnectionPatch(xyA=(m[0], m[1]), coordsA=axes[0].transData, xyB=(m[2], m[3]),
                                           coordsB=axes[1].transData, color="#ffd400", linewidth=0.5, alpha=0.7))
        fig.tight_layout()
        suffix = "" if run.get("px_scale", 1.0) == 1 else f"_px{run['px_scale']:g}"
        path = out / f"{condition.replace(' ', '_')}{suffix}{'_' + run['lever'] if run.get('lever') not in (None, '', 'served') else ''}.png"
        fig.savefig(path)
        plt.close(fig)
        from PIL import Image  # matplotlib's own dependency: 256 colours keep the PNG small

        Image.open(path).convert("RGB").quantize(256).save(path, optimize=True)
        written.append(path)
    return written


def write(results: list[Path], out: Path) -> None:
    from indexer.serving.photo_checks import PHOTO_LIMITS

    runs, work = [], None
    for path in results:
        result = json.loads(path.read_text())
        work = work or path.parent
        runs += result["runs"]
        before = result.get("machine_before", result["machine_after"])
        print(f"<!-- {path.name}: {json.dumps(result['settings'])}; cpu {before['cpu']}, "
              f"load {before['loadavg']} -> {result['machine_after']['loadavg']} -->")
    sweeps = [r for r in runs if r["tag"] == "sweep"]
    runs = [r for r in runs if r["tag"] != "sweep"]
    for run in sweeps:
        print(f"sweep, {run['descriptor']}:\n" + "\n".join(sweep_table(run)), "\n")
    print("\n".join(condition_table(runs)), "\n")
    print("\n".join(second_photo_table([r for r in runs if any(len(q["files"]) == 2 for q in r["rows"])])), "\n")
    for run in runs + sweeps:
        print(f"measures, {run['descriptor']} {run['tag']}:\n" + "\n".join(measures_table(run)), "\n")
        print(f"refused by {PHOTO_LIMITS}, {run['descriptor']} {run['tag']}:\n" + "\n".join(refused(run, PHOTO_LIMITS)),
              "\n")
    for path in pictures(runs[0], work, out / "field_photos"):
        print("picture", path)
