"""Retrieval metrics of the thesis (§1.10): ordered set (per query, ranked) and unordered set
(all queries' scores pooled and cut by a threshold).

Conventions
-----------
- Higher score = more similar. Callers negate BoW distances (``-bow_distance``); thresholds
  reported for BoW are then negated distances too.
- Unordered set: a score is predicted relevant when ``score >= threshold``. The default
  thresholds are the distinct observed scores (each one an operating point); the ROC curve
  also starts at (0, 0) for a threshold of +inf.
- Ordered set ties (``ties=``): ``"pessimistic"`` (default) ranks non-relevant items first among
  equal scores, so integer scores such as GV match counts (often many zeros) never gain from
  the order of the database; ``"stable"`` keeps the database order among equal scores. Beyond
  that, order is stable, so every result is deterministic.
- Standard deviations over queries are population std (ddof=0).
- Undefined values: precision with nothing predicted relevant is NaN; a query with no relevant
  item raises ValueError (its AP / R-P are undefined).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

TIES = ("pessimistic", "stable")
RECALL_AT = (25, 50, 100, 200)


# --------------------------------------------------------------------------- validation


def _scores_and_labels(scores, relevant) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, dtype=np.float64)
    r = np.asarray(relevant)
    if s.ndim != 1:
        raise ValueError(f"scores must be (n,); got shape {s.shape}")
    if r.shape != s.shape:
        raise ValueError(f"relevance mask shape {r.shape} differs from scores shape {s.shape}")
    if r.dtype != bool:
        if not np.isin(r, (0, 1)).all():
            raise ValueError("relevance mask must be boolean (or 0/1)")
        r = r.astype(bool)
    if np.isnan(s).any():
        raise ValueError("scores contain NaN")
    return s, r


def _check_k(k: int) -> int:
    if isinstance(k, bool) or int(k) != k or k < 1:
        raise ValueError(f"K must be a positive integer; got {k!r}")
    return int(k)


def _check_ties(ties: str) -> None:
    if ties not in TIES:
        raise ValueError(f"ties must be one of {TIES}; got {ties!r}")


# --------------------------------------------------------------------------- ordered set


def ranked_relevance(scores, relevant, ties: str = "pessimistic") -> np.ndarray:
    """Relevance of the items in rank order (best first).

    scores (n,), relevant (n,) bool -> (n,) bool. See the module notes for ``ties``.
    """
    s, r = _scores_and_labels(scores, relevant)
    _check_ties(ties)
    if ties == "pessimistic":
        order = np.lexsort((r, -s))  # by score descending, then non-relevant (False) first
    else:
        order = np.argsort(-s, kind="stable")
    return r[order]


def _hits(scores, relevant, ties: str) -> tuple[np.ndarray, int]:
    ranked = ranked_relevance(scores, relevant, ties)
    n_relevant = int(ranked.sum())
    if n_relevant == 0:
        raise ValueError("query has no relevant item: its ranking metrics are undefined")
    return np.cumsum(ranked), n_relevant


def precision_at_k(scores, relevant, k: int, ties: str = "pessimistic") -> float:
    """P@K = p(K) / K (eq. 1.12). K beyond the list counts the missing ranks as misses."""
    k = _check_k(k)
    hits, _ = _hits(scores, relevant, ties)
    return float(hits[min(k, len(hits)) - 1]) / k


def recall_at_k(scores, relevant, k: int, ties: str = "pessimistic") -> float:
    """R@K = p(K) / |I| (eq. 1.13)."""
    k = _check_k(k)
    hits, n_relevant = _hits(scores, relevant, ties)
    return float(hits[min(k, len(hits)) - 1]) / n_relevant


def precision_at_1(scores, relevant, ties: str = "pessimistic") -> float:
    """1.0 when the best-scored item is relevant (§1.10.2)."""
    return precision_at_k(scores, relevant, 1, ties)


def r_precision(scores, relevant, ties: str = "pessimistic") -> float:
    """P@|I|: precision at the rank equal to the number of relevant items."""
    hits, n_relevant = _hits(scores, relevant, ties)
    return float(hits[n_relevant - 1]) / n_relevant


def os_pr_curve(scores, relevant, ties: str = "pessimistic") -> tuple[np.ndarray, np.ndarray]:
    """Ordered-set PR (eq. 1.14): (R@K, P@K) at each rank K holding a relevant item.

    -> (recall (|I|,), precision (|I|,)), in rank order.
    """
    ranked = ranked_relevance(scores, relevant, ties)
    ranks = np.flatnonzero(ranked) + 1
    if len(ranks) == 0:
        raise ValueError("query has no relevant item: its ranking metrics are undefined")
    found = np.arange(1, len(ranks) + 1)
    return found / len(ranks), found / ranks


def average_precision(scores, relevant, ties: str = "pessimistic") -> float:
    """AP: mean of the P@K of the OS-PR curve (Table 1.5)."""
    return float(os_pr_curve(scores, relevant, ties)[1].mean())


def mean_os_pr_curve(
    per_query_scores: Sequence, per_query_relevance: Sequence, ties: str = "pessimistic", recall_levels=None
) -> tuple[np.ndarray, np.ndarray]:
    """OS-PR curve averaged over queries (thesis figures 3.7, 3.8).

    At each recall level, a query contributes its P@K at the first rank K where its recall reaches
    the level. Default levels (1..R)/R need every query to have the same R relevant items (the
    thesis's 11), and then average the P@K of the r-th relevant item exactly.
    -> (recall levels (L,), mean precision (L,)).
    """
    curves = [os_pr_curve(s, r, ties) for s, r in _queries(per_query_scores, per_query_relevance)]
    if recall_levels is None:
        sizes = {len(rec) for rec, _ in curves}
        if len(sizes) != 1:
            raise ValueError(f"queries have different numbers of relevant items {sorted(sizes)}; pass recall_levels")
        size = sizes.pop()
        levels = np.arange(1, size + 1) / size
    else:
        levels = np.asarray(recall_levels, dtype=np.float64)
        if levels.ndim != 1 or (levels <= 0).any() or (levels > 1).any():
            raise ValueError("recall_levels must be a 1-D array in (0, 1]")
    stacked = np.empty((len(curves), len(levels)))
    for row, (rec, prec) in enumerate(curves):
        at = np.searchsorted(rec, levels - 1e-12, side="left")
        stacked[row] = prec[np.minimum(at, len(prec) - 1)]
    return levels, stacked.mean(axis=0)


# --------------------------------------------------------------------------- unordered set


@dataclass(frozen=True)
class Confusion:
    """Confusion counts per threshold (score >= threshold is predicted relevant).

    thresholds, tp, fp, fn, tn: (T,) arrays; thresholds in decreasing order by default.
    """

    thresholds: np.ndarray
    tp: np.ndarray
    fp: np.ndarray
    fn: np.ndarray
    tn: np.ndarray

    @property
    def precision(self) -> np.ndarray:
        """TP / (TP + FP) (eq. 1.7); NaN where nothing is predicted relevant."""
        predicted = self.tp + self.fp
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(predicted > 0, self.tp / np.maximum(predicted, 1), np.nan)

    @property
    def recall(self) -> np.ndarray:
        """TP / (TP + FN) (eq. 1.8), also the TPR."""
        return self.tp / np.maximum(self.tp + self.fn, 1)

    tpr = recall

    @property
    def f1(self) -> np.ndarray:
        """2TP / (2TP + FP + FN) (eq. 1.9)."""
        return 2 * self.tp / np.maximum(2 * self.tp + self.fp + self.fn, 1)

    @property
    def fpr(self) -> np.ndarray:
        """FP / (FP + TN) (eq. 1.10)."""
        return self.fp / np.maximum(self.fp + self.tn, 1)


def confusion_counts(scores, relevant, thresholds=None) -> Confusion:
    """Confusion counts of the unordered set at each threshold.

    scores (n,), relevant (n,) bool, thresholds (T,) or None (= the distinct scores, decreasing).
    """
    s, r = _scores_and_labels(scores, relevant)
    n_pos = int(r.sum())
    n_neg = len(r) - n_pos
    if thresholds is None:  # one sort; counts at the last rank of each distinct score
        order = np.argsort(-s)  # the order inside a group of equal scores does not matter here
        ranked_s, ranked_r = s[order], r[order]
        last = np.flatnonzero(np.diff(ranked_s) != 0)
        last = np.append(last, len(s) - 1) if len(s) else last
        tp = np.cumsum(ranked_r)[last]
        fp = (last + 1) - tp
        t = ranked_s[last]
    else:
        t = np.asarray(thresholds, dtype=np.float64).reshape(-1)
        if np.isnan(t).any():
            raise ValueError("thresholds contain NaN")
        pos = np.sort(s[r])
        neg = np.sort(s[~r])
        tp = n_pos - np.searchsorted(pos, t, side="left")
        fp = n_neg - np.searchsorted(neg, t, side="left")
    return Confusion(t, tp, fp, n_pos - tp, n_neg - fp)


def us_pr_curve(scores, relevant) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unordered-set PR curve: (recall (T,), precision (T,), thresholds (T,)) at the distinct
    scores, from the highest threshold (low recall) down."""
    c = confusion_counts(scores, relevant)
    return c.recall, c.precision, c.thresholds


def _roc_from(c: Confusion) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if c.tp[-1] + c.fn[-1] == 0 or c.fp[-1] + c.tn[-1] == 0:
        raise ValueError("ROC needs both relevant and non-relevant scores")
    return (np.concatenate([[0.0], c.fpr]), np.concatenate([[0.0], c.tpr]),
            np.concatenate([[np.inf], c.thresholds]))


def roc_curve(scores, relevant) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ROC: (FPR (T+1,), TPR (T+1,), thresholds (T+1,)) from (0, 0) at +inf to (1, 1)."""
    s, r = _scores_and_labels(scores, relevant)
    if len(s) == 0:
        raise ValueError("ROC needs both relevant and non-relevant scores")
    return _roc_from(confusion_counts(s, r))


def auc(fpr, tpr) -> float:
    """Area under a curve by the trapezoidal rule (eq. 1.11); points in increasing FPR."""
    x = np.asarray(fpr, dtype=np.float64)
    y = np.asarray(tpr, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1 or len(x) < 2:
        raise ValueError("auc needs two 1-D arrays of the same length >= 2")
    if (np.diff(x) < 0).any():
        raise ValueError("FPR must be non-decreasing")
    return float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0))


def roc_auc(scores, relevant) -> float:
    """AUC of the ROC curve. With tied scores forming one step this equals the probability that
    a random relevant score beats a random non-relevant one, ties counting one half."""
    fpr, tpr, _ = roc_curve(scores, relevant)
    return auc(fpr, tpr)


@dataclass(frozen=True)
class BestF1:
    f1: float
    threshold: float
    precision: float
    recall: float


def best_f1(scores, relevant) -> BestF1:
    """Highest F1 over the distinct-score thresholds; among equal F1 the highest threshold."""
    return _best_f1_from(confusion_counts(scores, relevant))


def _best_f1_from(c: Confusion) -> BestF1:
    f1 = c.f1
    best = int(np.argmax(f1))  # first = highest threshold
    return BestF1(float(f1[best]), float(c.thresholds[best]), float(c.precision[best]), float(c.recall[best]))


# --------------------------------------------------------------------------- novel surfaces


@dataclass(frozen=True)
class ThresholdChoice:
    threshold: float
    true_accept_rate: float
    false_accept_rate: float


def choose_threshold(positive_scores, negative_scores, rate: float = 0.01) -> ThresholdChoice:
    """Smallest threshold whose false-accept rate (negatives scoring >= it) is <= ``rate``.

    Any threshold in (n_(a+1), t] accepts the same scores, where n_(a+1) is the (⌊rate·N⌋ + 1)-th
    highest negative; the one returned is t = the smallest observed score (either set) above
    n_(a+1), so that GV thresholds stay integers (just above n_(a+1) if no score is above it).
    """
    pos = np.asarray(positive_scores, dtype=np.float64).reshape(-1)
    neg = np.asarray(negative_scores, dtype=np.float64).reshape(-1)
    if not 0.0 <= float(rate) <= 1.0:
        raise ValueError(f"rate must be in [0, 1]; got {rate!r}")
    if len(neg) == 0 or len(pos) == 0:
        raise ValueError("need at least one positive and one negative score")
    if np.isnan(pos).any() or np.isnan(neg).any():
        raise ValueError("scores contain NaN")
    allowed = int(np.floor(float(rate) * len(neg) + 1e-9))
    everything = np.concatenate([pos, neg])
    if allowed >= len(neg):
        threshold = float(everything.min())
    else:
        bound = np.sort(neg)[::-1][allowed]  # the highest negative that must be rejected
        above = everything[everything > bound]
        threshold = float(above.min()) if len(above) else float(np.nextafter(bound, np.inf))
    return ThresholdChoice(threshold, float(np.mean(pos >= threshold)), float(np.mean(neg >= threshold)))


def threshold_for_false_accept_rate(positive_scores, negative_scores, rate: float = 0.01) -> float:
    """Threshold of `choose_threshold` (see there; its result also carries the true-accept rate)."""
    return choose_threshold(positive_scores, negative_scores, rate).threshold


# --------------------------------------------------------------------------- summary


def _queries(per_query_scores: Sequence, per_query_relevance: Sequence):
    if len(per_query_scores) != len(per_query_relevance):
        raise ValueError(
            f"{len(per_query_scores)} score vectors but {len(per_query_relevance)} relevance masks"
        )
    if len(per_query_scores) == 0:
        raise ValueError("no queries")
    for index, (s, r) in enumerate(zip(per_query_scores, per_query_relevance)):
        try:
            yield _scores_and_labels(s, r)
        except ValueError as error:
            raise ValueError(f"query {index}: {error}") from None


def per_query_metrics(per_query_scores: Sequence, per_query_relevance: Sequence, ties: str = "pessimistic",
                      recall_at: Sequence[int] = RECALL_AT) -> dict[str, np.ndarray]:
    """Ordered-set metrics of every query: {"p_at_1", "r_precision", "average_precision",
    "recall_at_<K>"...} each (Q,) float64."""
    _check_ties(ties)
    ks = [_check_k(k) for k in recall_at]
    rows: dict[str, list[float]] = {"p_at_1": [], "r_precision": [], "average_precision": []}
    for k in ks:
        rows[f"recall_at_{k}"] = []
    for index, (s, r) in enumerate(_queries(per_query_scores, per_query_relevance)):
        ranked = ranked_relevance(s, r, ties)
        hits = np.cumsum(ranked)
        n_relevant = int(hits[-1]) if len(hits) else 0
        if n_relevant == 0:
            raise ValueError(f"query {index}: no relevant item, its ranking metrics are undefined")
        ranks = np.flatnonzero(ranked) + 1
        rows["p_at_1"].append(float(ranked[0]))
        rows["r_precision"].append(hits[n_relevant - 1] / n_relevant)
        rows["average_precision"].append(float(np.mean(np.arange(1, n_relevant + 1) / ranks)))
        for k in ks:
            rows[f"recall_at_{k}"].append(hits[min(k, len(hits)) - 1] / n_relevant)
    return {name: np.asarray(values, dtype=np.float64) for name, values in rows.items()}


def summarise(per_query_scores: Sequence, per_query_relevance: Sequence, ties: str = "pessimistic") -> dict:
    """The numbers of the thesis's tables for one experiment (JSON-ready).

    per_query_scores: Q score vectors (n_q,) (higher = more similar), per_query_relevance: Q bool
    masks. Ordered set per query: P@1, R-Precision, mAP (mean and std over queries), R@25/50/100/200
    (mean). Unordered set (all scores pooled): ROC AUC, best F1 with its threshold, precision, recall.
    """
    per_query = per_query_metrics(per_query_scores, per_query_relevance, ties)
    pooled_scores = np.concatenate([np.asarray(s, dtype=np.float64).reshape(-1) for s in per_query_scores])
    pooled_relevant = np.concatenate([np.asarray(r).reshape(-1).astype(bool) for r in per_query_relevance])
    pooled = confusion_counts(pooled_scores, pooled_relevant)  # one sort serves AUC and F1
    f1 = _best_f1_from(pooled)
    summary: dict = {
        "n_queries": len(per_query_scores),
        "n_scores": int(len(pooled_scores)),
        "n_relevant": int(pooled_relevant.sum()),
        "ties": ties,
        "p_at_1": float(per_query["p_at_1"].mean()),
        "p_at_1_std": float(per_query["p_at_1"].std()),
        "r_precision": float(per_query["r_precision"].mean()),
        "r_precision_std": float(per_query["r_precision"].std()),
        "map": float(per_query["average_precision"].mean()),
        "map_std": float(per_query["average_precision"].std()),
        "auc": auc(*_roc_from(pooled)[:2]) if not pooled_relevant.all() else float("nan"),
        "best_f1": f1.f1,
        "best_f1_threshold": f1.threshold,
        "best_f1_precision": f1.precision,
        "best_f1_recall": f1.recall,
    }
    for k in RECALL_AT:
        summary[f"recall_at_{k}"] = float(per_query[f"recall_at_{k}"].mean())
    return summary
