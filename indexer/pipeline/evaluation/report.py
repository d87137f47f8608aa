"""The report of `barkid eval`: report.json, report.md laid out like the thesis's tables, and the
curve figures."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from indexer.pipeline.evaluation import plots, retrieval_metrics

REPORT_FORMAT = "barkid-eval/1"
DESCRIPTOR_LABELS = {"sift": "SIFT", "rootsift": "RootSIFT", "sift-chroma": "SIFT-chroma", "deepbark": "DeepBark", "squeezebark": "SqueezeBark",
                     "disk": "DISK", "aliked": "ALIKED", "disk-sift": "DISK@SIFT", "aliked-sift": "ALIKED@SIFT"}
SCORING_LABELS = {"union_gv": "union GV", "sum_gv": "sum GV", "calibrated_gv": "calibrated GV"}  # else upper case
CURVE_PLOTTERS = {"os_pr": plots.plot_os_pr, "us_pr": plots.plot_us_pr, "roc": plots.plot_roc}
# (column, summary key, with the std over queries) of the retrieval tables
TABLE_METRICS = (("P@1", "p_at_1", True), ("R-P", "r_precision", True), ("mAP", "map", True),
                 ("AUC", "auc", False), ("F1", "best_f1", False))


def _metric_cell(summary: dict, key: str, with_std: bool) -> str:
    """One table cell: the metric `key` of `summary`, with its std over queries if asked; "–"
    where it was not measured."""
    value = summary.get(key)
    if value is None or not np.isfinite(value):
        return "–"
    return f"{value:.3f} ±{summary[key + '_std']:.3f}" if with_std else f"{value:.3f}"


def descriptor_label(descriptor: str) -> str:
    """The name of a descriptor in tables and figure legends ("deepbark" → "DeepBark"; a fusion
    "sift+deepbark" → "SIFT+DeepBark")."""
    return "+".join(DESCRIPTOR_LABELS[name] for name in descriptor.split("+"))


def scoring_label(scoring: str) -> str:
    """The name of a scoring in tables and legends ("gv" → "GV", "union_gv" → "union GV")."""
    return SCORING_LABELS.get(scoring, scoring.upper())


def _retrieval_table(rows: list[tuple[str, str, dict]]) -> list[str]:
    """Markdown lines of a Table 3.4-like table; rows (descriptor label, scoring, summary)."""
    lines = ["| Descriptor | Scoring | " + " | ".join(m for m, _, _ in TABLE_METRICS) + " |",
             "|---|---|" + "---|" * len(TABLE_METRICS)]
    for descriptor, scoring, summary in rows:
        lines.append(f"| {descriptor} | {scoring_label(scoring)} | "
                     + " | ".join(_metric_cell(summary, key, std) for _, key, std in TABLE_METRICS) + " |")
    return lines


def write_markdown(report: dict, path: Path) -> Path:
    """The report laid out like the thesis's tables (3.4, 3.8, 3.6, 3.5, 3.1)."""
    lines = _dataset_section(report) + _settings_section(report) + _main_section(report.get("main", []))
    if report.get("fusion"):
        lines += _fusion_section(report["fusion"], report["conf"].get("similarity_tolerance"))
    for sweep in report.get("sweep", []):
        lines += _sweep_section(sweep)
    lines += _generalisation_section(report.get("generalisation", []))
    for grid in report.get("grid", []):
        lines += _grid_section(grid)
    t = report["timing"]
    timing = (f"- LR + GV: {t['ms_per_pair']:.2f} ms per comparison ({t['pairs']} comparisons scored in this run, "
              f"one thread)" if t.get("pairs") else "- LR + GV: every score came from the cache")
    lines += ["## Timing", "", timing, f"- total {t.get('total_s', 0):.0f} s", ""]
    if report.get("figures"):
        lines += ["## Figures", ""] + [f"- `{f}`" for f in report["figures"]] + [""]
    lines += ["Command:", "", "```", report["command"], "```", ""]
    path.write_text("\n".join(lines))
    return path


def _dataset_section(report: dict) -> list[str]:
    """The title and what was evaluated: layout, counts, splits, vocabulary size, notes."""
    lines = [f"# barkid eval — {report['dataset']['root']}", ""]
    d = report["dataset"]
    lines += [f"Dataset: {d['layout']} layout, {d['surfaces']} surfaces, {d['photos']} photos, "
              f"{d['distractors']} distractors; test split `{report['conf']['split']}` "
              f"({d['test_surfaces']} surfaces); vocabulary from split `{report['conf']['train_split']}` "
              f"({d['train_surfaces']} surfaces), k = {report['conf']['k']}.", ""]
    for note in d.get("notes", []):
        lines.append(f"- {note}")
    lines.append("")
    return lines


def _settings_section(report: dict) -> list[str]:
    """One row of signature settings per descriptor."""
    lines = ["## Settings per descriptor", "",
             "| Descriptor | model | φ | σ | γ | patch mode | keypoints/photo | source |", "|---|---|---|---|---|---|---|---|"]
    for entry in report["descriptors"]:
        c = entry["signature_conf"]
        label = descriptor_label(entry["descriptor"]) + (f" ({entry['family']} model)" if entry.get("family") else "")
        keypoints = (f"{entry['keypoints_mean']:.1f} ±{entry['keypoints_std']:.1f}" if "keypoints_mean" in entry
                     else "–")
        lines.append(f"| {label} | `{entry['model_id']}` | {c['phi']:g} | {c['sigma']:g} | "
                     f"{c['max_keypoints']} | {c['patch_mode']} | {keypoints} | {entry['source']} |")
    lines.append("")
    return lines


def _main_section(main: list[dict]) -> list[str]:
    """Table 3.4 of the main experiment, and Table 3.8 of its BoW rows."""
    if not main:
        return []
    n = main[0]["summary"]["n_queries"]
    lines = [f"## Retrieval (Table 3.4 layout): {n} queries, {main[0]['distractors']} distractors", ""]
    lines += _retrieval_table([(descriptor_label(r["descriptor"]), r["scoring"], r["summary"]) for r in main])
    lines += ["", "Mean ± std over queries for P@1, R-P and mAP; AUC and best F1 on all scores pooled.", ""]
    bow = [r for r in main if r["scoring"] == "bow"]
    if bow:
        lines += ["### BoW as a pre-filter (Table 3.8 layout)", "",
                  "| Descriptor | R@25 | R@50 | R@100 | R@200 |", "|---|---|---|---|---|"]
        for r in bow:
            s = r["summary"]
            lines.append(f"| {descriptor_label(r['descriptor'])}-{r['distractors']} | "
                         + " | ".join(f"{s[f'recall_at_{k}']:.3f}" for k in retrieval_metrics.RECALL_AT) + " |")
        lines.append("")
    return lines


def _sweep_section(sweep: dict) -> list[str]:
    """Table 3.6: one descriptor's metrics per number of added distractors."""
    levels = sorted({int(level) for r in sweep["rows"] for level in r["levels"]})
    lines = [f"## Distractor sweep, {descriptor_label(sweep['descriptor'])} (Table 3.6 layout)", "",
             f"Reached: {', '.join(f'{s.upper()} {n}' for s, n in sweep['reached'].items())} added negatives "
             f"(asked {', '.join(str(x) for x in sweep['asked'])}; {sweep['available']} available).", ""]
    lines += ["| Scoring | Metric | " + " | ".join(str(x) for x in levels) + " |",
              "|---|---|" + "---|" * len(levels)]
    for r in sweep["rows"]:
        for metric, key, std in TABLE_METRICS:
            cells = [(_metric_cell(r["levels"][str(x)], key, std) if str(x) in r["levels"] else "–") for x in levels]
            lines.append(f"| {r['scoring'].upper()} | {metric} | " + " | ".join(cells) + " |")
    lines.append("")
    for note in sweep.get("notes", []):
        lines.append(f"- {note}")
    lines.append("")
    return lines


def _generalisation_section(gen: list[dict]) -> list[str]:
    """Table 3.5: the per-family experiment's rows."""
    if not gen:
        return []
    lines = ["## Generalisation across families (Table 3.5 layout)", "",
             "Vocabulary from the training-split photos of the first family and, for a learned "
             "descriptor, the model trained on that family alone; queries from the second family.", ""]
    lines += _retrieval_table([(f"{descriptor_label(r['descriptor'])} ({r['direction']})", r["scoring"],
                                r["summary"]) for r in gen])
    lines.append("")
    return lines


def _grid_section(grid: dict) -> list[str]:
    """Table 3.1: GV and LR mAP per φ × σ, and the values chosen."""
    lines = [f"## Grid search φ × σ, {descriptor_label(grid['descriptor'])} (Table 3.1 layout)", "",
             f"mAP of {grid['n_queries']} random `{grid['split']}` queries against the {grid['n_database']} "
             f"photos of that split ({grid['validation_surfaces']} surfaces).", ""]
    sigmas = sorted({c["sigma"] for c in grid["cells"]})
    lines += ["| φ | " + " | ".join(f"GV σ={s:g}" for s in sigmas) + " | "
              + " | ".join(f"LR σ={s:g}" for s in sigmas) + " |",
              "|---|" + "---|" * (2 * len(sigmas))]
    for phi in sorted({c["phi"] for c in grid["cells"]}):
        cells = {c["sigma"]: c for c in grid["cells"] if c["phi"] == phi}
        lines.append(f"| {phi:g} | " + " | ".join(f"{cells[s]['gv']['map']:.3f}" for s in sigmas) + " | "
                     + " | ".join(f"{cells[s]['lr']['map']:.3f}" for s in sigmas) + " |")
    ch = grid["chosen"]
    lines += ["", f"Chosen: φ = {ch['phi']:g}, σ = {ch['sigma']:g} (best {grid['best_scoring'].upper()} "
              f"mAP {ch['map']:.3f}).", ""]
    return lines


def _fusion_section(fusion: dict, similarity_tolerance: float | None = None) -> list[str]:
    """Markdown lines on the fused rows: what the calibrators saw, and both combinations."""
    c = fusion["calibration"]
    union = ("GV on the union of both descriptors' mutual matches" if similarity_tolerance is None else
             f"both descriptors' GV matches fit one similarity, and their mutual matches within "
             f"{similarity_tolerance:g} of the keypoint extent counted (the service's score)")
    lines = [f"### Fusion {descriptor_label(fusion['descriptor'])}", "",
             f"Union GV: {union}; sum GV: the two GV scores "
             f"added; calibrated GV: each GV score mapped to P(same surface) by isotonic regression fit on "
             f"the `{c['split']}` split ({c['surfaces']} surfaces, {c['photos']} photos, {c['pairs']} pairs, "
             f"{c['same_surface_pairs']} of the same surface), combined by `{fusion['kept']}`, ties broken by "
             f"the summed GV score.", "",
             "| combination | mAP | P@1 | R-P | mAP without tie-break |", "|---|---|---|---|---|"]
    for name, m in fusion["combinations"].items():
        mark = " (row)" if name == fusion["kept"] else ""
        lines.append(f"| {name}{mark} | {m['map']:.3f} | {m['p_at_1']:.3f} | {m['r_precision']:.3f} | "
                     f"{m['without_tie_break']['map']:.3f} |")
    if fusion.get("score_gaps"):
        lines += ["", "Where a novel-surface threshold can go (per query: best GV score against other surfaces, "
                  "and against its own; threshold: the geometric middle above the highest impostor, as the "
                  "service's default; known: queries whose own best reaches it):", "",
                  "| score | queries | other surfaces max / p99 / median | own surface min / p1 / median | "
                  "threshold | known |", "|---|---|---|---|---|---|"]
        for name, g in fusion["score_gaps"].items():
            i, o = g["impostor_best"], g["genuine_best"]
            label = scoring_label(name) if name in ("sum_gv", "union_gv") else descriptor_label(name)
            lines.append(f"| {label} | {g['queries']} | "
                         f"{i['max']:g} / {i['p99']:g} / {i['median']:g} | {o['min']:g} / {o['p1']:g} / "
                         f"{o['median']:g} | {g['threshold']:g} | {g['known_rate']:.3f} |")
    return lines + [""]


def curve_label(descriptor: str, scoring: str, extra: str = "") -> str:
    """The legend entry of one curve: "DeepBark GV", with `extra` appended (e.g. a direction)."""
    return f"{descriptor_label(descriptor)} {scoring_label(scoring)}{extra}"


def plot_curve_figures(curves: dict[str, dict], folder: Path, prefix: str,
                       title: Callable[[str], str]) -> list[Path]:
    """One figure FOLDER/<prefix><kind>.png per curve kind ("os_pr", "us_pr", "roc") that has
    any curve; curves {kind: {legend label: (x, y)}}; title maps the curve name ("OS-PR") to the
    figure's title. Returns the paths written."""
    paths = []
    for kind, plot in CURVE_PLOTTERS.items():
        if curves.get(kind):
            paths.append(plot(curves[kind], folder / f"{prefix}{kind}.png",
                              title=title(kind.upper().replace("_", "-"))))
    return paths


def plot_histogram_figure(curves: dict, folder: Path, descriptor: str, scoring: str) -> Path:
    """FOLDER/histogram_<descriptor>_<scoring>.png: the scores of relevant and of non-relevant
    pairs (curves["relevant_scores"], curves["non_relevant_scores"], 1-d arrays)."""
    return plots.plot_score_histograms(
        curves["relevant_scores"], curves["non_relevant_scores"], folder / f"histogram_{descriptor}_{scoring}.png",
        title=f"{curve_label(descriptor, scoring)}: scores of relevant / non-relevant pairs",
        xlabel="-BoW l2² distance" if scoring == "bow" else "accepted matches")


def write_json(report: dict, path: Path) -> Path:
    """report.json; numpy arrays and numbers and paths written as plain JSON values."""
    path.write_text(json.dumps(report, indent=1, default=_json_default))
    return path


def _json_default(value: object) -> object:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")
