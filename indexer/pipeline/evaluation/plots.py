"""PNG figures of an evaluation (matplotlib, Agg backend): OS-PR, US-PR and ROC curves (thesis
figures 3.7, 3.8, 3.11–3.13) and the relevant / non-relevant score histograms (figure 3.16).

Curves are given as {label: (x (n,), y (n,))}; every function writes one PNG and returns its path.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

Curve = tuple[np.ndarray, np.ndarray]
_STYLES = {"bow": ":", "lr": "--", "gv": "-"}
_FUSED_STYLES = {"union": "-.", "sum": "--", "calibrated": ":"}  # fused GV rows ('SIFT+DeepBark sum GV')


def _style(label: str) -> str:
    """Line style by the scoring method named in the label ('SIFT GV' -> solid); the colour
    follows the label's first word (the descriptor), so one descriptor's scorings share it."""
    words = label.lower().replace("/", " ").split()
    for fusion, style in _FUSED_STYLES.items():
        if fusion in words:
            return style
    for scoring, style in _STYLES.items():
        if scoring in words:
            return style
    return "-"


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_curves(curves: Mapping[str, Curve], path: str | Path, *, title: str, xlabel: str,
                ylabel: str, diagonal: bool = False, legend_title: str | None = None) -> Path:
    """One line per label, x and y in [0, 1]."""
    if not curves:
        raise ValueError(f"no curves to plot for {title!r}")
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    colours: dict[str, str] = {}
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for label, (x, y) in curves.items():
        words = label.split()
        # "SIFT GV" -> colour of SIFT; "GV 600" (a sweep) -> colour of 600.
        group = " ".join(words[1:]) if words[0].lower() in _STYLES else words[0]
        colour = colours.setdefault(group, palette[len(colours) % len(palette)])
        ax.plot(np.asarray(x, float), np.asarray(y, float), _style(label), color=colour, label=label,
                linewidth=1.4)
    if diagonal:
        ax.plot([0, 1], [0, 1], color="grey", linewidth=0.8, linestyle=(0, (1, 3)), label="chance")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, title=legend_title, title_fontsize=7, loc="best")
    return _save(fig, path)


def plot_os_pr(curves: Mapping[str, Curve], path: str | Path, title: str = "OS-PR") -> Path:
    """Ordered-set PR: mean P@K at the rank of each relevant photo against recall (thesis eq. 1.14)."""
    return plot_curves(curves, path, title=title, xlabel="Recall (R@K)", ylabel="Precision (P@K)")


def plot_us_pr(curves: Mapping[str, Curve], path: str | Path, title: str = "US-PR") -> Path:
    """Unordered-set PR: precision against recall over score thresholds, all queries pooled."""
    return plot_curves(curves, path, title=title, xlabel="Recall", ylabel="Precision")


def plot_roc(curves: Mapping[str, Curve], path: str | Path, title: str = "ROC") -> Path:
    """Recall against false-positive rate over score thresholds, all queries pooled."""
    return plot_curves(curves, path, title=title, xlabel="False positive rate", ylabel="Recall",
                       diagonal=True)


def plot_score_histograms(relevant: np.ndarray, non_relevant: np.ndarray, path: str | Path, *,
                          title: str, xlabel: str = "score", bins: int = 60) -> Path:
    """Normalised histograms of the scores of relevant and non-relevant (query, photo) pairs.

    relevant (n_r,), non_relevant (n_n,) float. The y axis is a density per class (log scale), so
    that the 11 relevant photos of a query show against hundreds of others.
    """
    relevant = np.asarray(relevant, float)
    non_relevant = np.asarray(non_relevant, float)
    both = np.concatenate([relevant, non_relevant])
    both = both[np.isfinite(both)]
    if both.size == 0:
        raise ValueError(f"no scores to plot for {title!r}")
    lo, hi = float(both.min()), float(both.max())
    if hi <= lo:
        hi = lo + 1.0
    edges = np.linspace(lo, hi, bins + 1)
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    ax.hist(non_relevant, bins=edges, density=True, alpha=0.55, color="tab:red",
            label=f"non-relevant ({non_relevant.size})")
    ax.hist(relevant, bins=edges, density=True, alpha=0.55, color="tab:blue",
            label=f"relevant ({relevant.size})")
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)
