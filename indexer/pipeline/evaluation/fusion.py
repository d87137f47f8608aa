"""`barkid eval --fusion A+B`: the GV of two descriptors of the same keypoints, fused three ways.

The learned descriptors' patches are cut at SIFT's keypoints, so a photo's SIFT and DeepBark
signatures share their keypoints and a match of either is a (query keypoint, database keypoint)
pair of the same two images. The rows this adds beside each descriptor's own GV:

- union GV: GV (the same α, ρ) on the union of both descriptors' mutual nearest-neighbour
  matches (`indexer.core.matching.verify_match_union`), so one descriptor's matches can support
  the other's; never below either descriptor's GV on a pair.
- sum GV: the two GV score matrices added (the simple baseline).
- calibrated GV: each descriptor's GV score mapped to P(same surface) by an isotonic regression
  (scikit-learn) fit on the query × database pairs of the calibration split (validation, never the
  queries' split), as in wildlife-tools' WildFusion, then combined. Both combinations are
  measured — the mean of the probabilities (WildFusion's) and the sum of the log-odds (naive
  Bayes on independent evidence) — and `KEPT_COMBINATION` is the row. An isotonic fit is a step
  function, so many pairs share a probability (every pair above the highest impostor score gets
  1.0, every pair below the lowest genuine score 0.0); ties are broken by the summed GV score,
  exactly (lexicographic), since the metrics break ties pessimistically and a genuine pair tied
  with every impostor at 0.0 would otherwise rank last. Both combinations are also reported
  without the tie-break.
"""

from __future__ import annotations

import numpy as np

from indexer.core.signatures import Signature
from indexer.pipeline.calibrate import threshold_from_scores
from indexer.pipeline.evaluation.retrieval import DescriptorSetup, Runner, check_queries, relevance, summarise_scores

FUSED_SCORINGS = ("union_gv", "sum_gv", "calibrated_gv")
COMBINATIONS = ("mean_probability", "sum_log_odds")
KEPT_COMBINATION = "sum_log_odds"  # led on all three held-out forests: docs/eval/fusion.md
PROBABILITY_FLOOR = 1e-4  # probabilities clipped to [floor, 1 - floor] before the log-odds


def fit_calibrator(scores: np.ndarray, same_surface: np.ndarray):
    """An isotonic map from GV score to P(same surface): scores (n,) float, same_surface (n,) bool
    -> a fitted `sklearn.isotonic.IsotonicRegression` (clipped outside the fitted range)."""
    try:
        from sklearn.isotonic import IsotonicRegression
    except ImportError as error:  # scikit-learn comes with the `train` extra
        raise ValueError("--fusion needs scikit-learn (pip install -e '.[train]')") from error
    calibrator = IsotonicRegression(y_min=0.0, y_max=1.0, increasing=True, out_of_bounds="clip")
    return calibrator.fit(np.asarray(scores, np.float64), np.asarray(same_surface, np.float64))


def _probabilities(calibrator, scores: np.ndarray) -> np.ndarray:
    """(Q, n) probabilities of a (Q, n) score matrix, NaN kept where a pair is not scored."""
    out = np.full(scores.shape, np.nan)
    valid = np.isfinite(scores)
    out[valid] = calibrator.predict(scores[valid])
    return out


def combine(p_a: np.ndarray, p_b: np.ndarray, combination: str) -> np.ndarray:
    """Two (Q, n) probability matrices -> one (Q, n) score, higher = more likely the same surface."""
    if combination == "mean_probability":
        return 0.5 * (p_a + p_b)
    if combination == "sum_log_odds":
        a, b = (np.clip(p, PROBABILITY_FLOOR, 1.0 - PROBABILITY_FLOOR) for p in (p_a, p_b))
        return np.log(a / (1.0 - a)) + np.log(b / (1.0 - b))
    raise ValueError(f"unknown combination {combination!r}; expected one of {COMBINATIONS}")


def _with_tie_break(primary: np.ndarray, secondary: np.ndarray) -> np.ndarray:
    """Scores (Q, n) ordered by `primary`, ties by `secondary` (counts ≥ 0), exactly: the rank of
    each distinct primary value times (max secondary + 1), plus the secondary; NaN stays NaN."""
    out = np.full(primary.shape, np.nan)
    valid = np.isfinite(primary) & np.isfinite(secondary)
    _, level = np.unique(primary[valid], return_inverse=True)
    out[valid] = level * (float(secondary[valid].max(initial=0.0)) + 1.0) + secondary[valid]
    return out


def score_gap(scores: np.ndarray, relevant: np.ndarray) -> dict:
    """Where a novel-surface threshold can go on a (Q, Q) GV score matrix (NaN diagonal) of the
    queries against each other, relevant (Q, Q) bool: per query its best score against other
    surfaces (what a never-enrolled surface scores) and against its own. `threshold` is the rule
    of the service's default (`threshold_from_scores` with no impostor allowed: the geometric
    middle above the highest impostor), `known_rate` the share of queries whose best genuine
    score reaches it."""
    other = np.where(~relevant & np.isfinite(scores), scores, -np.inf).max(axis=1)
    own = np.where(relevant & np.isfinite(scores), scores, -np.inf).max(axis=1)
    keep = np.isfinite(other) & np.isfinite(own)
    other, own = other[keep], own[keep]
    fit = threshold_from_scores(own, other, target_far=0.0)
    return {"queries": int(keep.sum()),
            "impostor_best": {"max": float(other.max()), "p99": float(np.percentile(other, 99)),
                              "median": float(np.median(other))},
            "genuine_best": {"min": float(own.min()), "p1": float(np.percentile(own, 1)),
                             "median": float(np.median(own))},
            "threshold": fit.threshold, "known_rate": fit.true_accept_rate}


def _check_same_keypoints(sigs_a: list[Signature], sigs_b: list[Signature], names: tuple[str, str]) -> None:
    for a, b in zip(sigs_a, sigs_b):
        if a.keypoints.shape != b.keypoints.shape or not np.array_equal(a.keypoints, b.keypoints):
            raise ValueError(f"--fusion {'+'.join(names)}: a photo has {len(a.keypoints)} {names[0]} and "
                             f"{len(b.keypoints)} {names[1]} keypoints that differ; fusion needs the same keypoints")


def signature_pair(runner: Runner, setups: tuple[DescriptorSetup, DescriptorSetup], items,
                   label: str) -> tuple[list[Signature], list[Signature]]:
    """Both descriptors' signatures of `items` (cached), checked to share their keypoints."""
    sigs = tuple(runner.signatures(setup, items, label) for setup in setups)
    _check_same_keypoints(*sigs, (setups[0].name, setups[1].name))
    return sigs


def run_fusion(runner: Runner, setups: tuple[DescriptorSetup, DescriptorSetup], test_surfaces: list[str]) -> dict:
    """The fused rows of the main experiment: queries = photos of `test_surfaces` against each other.

    Returns {"rows": {scoring: (summary, curves)} for FUSED_SCORINGS, "calibration": what the
    calibrators were fit on, with their steps, "combinations": {combination: metrics with and
    without the tie-break}, "kept": KEPT_COMBINATION, "score_gaps": {A, B, "sum_gv", "union_gv": `score_gap`}}.
    """
    conf, dataset = runner.conf, runner.dataset
    calibration_surfaces = dataset.split(conf.calibration_split)
    if set(calibration_surfaces) & set(test_surfaces):
        raise ValueError(f"calibration split {conf.calibration_split!r} shares surfaces with the queries")
    calibration_items = dataset.photos_of(calibration_surfaces)
    check_queries(calibration_items, f"fusion calibration ({conf.calibration_split} split)")
    name = "+".join(s.name for s in setups)
    cal_sigs = signature_pair(runner, setups, calibration_items, f"calibration ({conf.calibration_split})")
    n_cal = len(calibration_items)
    cal = runner.fused_scores(cal_sigs, cal_sigs, np.arange(n_cal), desc=f"{name} {conf.calibration_split}")
    cal_same = relevance(calibration_items, calibration_items)
    valid = np.isfinite(cal["a"]["gv"])
    calibrators = [fit_calibrator(cal[side]["gv"][valid], cal_same[valid]) for side in "ab"]

    query_items = dataset.photos_of(test_surfaces)
    sigs = signature_pair(runner, setups, query_items, conf.split)
    nq = len(query_items)
    scores = runner.fused_scores(sigs, sigs, np.arange(nq), desc=f"{name} {conf.split} queries")
    relevant = relevance(query_items, query_items)
    gv_a, gv_b = scores["a"]["gv"], scores["b"]["gv"]
    gv_sum = gv_a + gv_b
    probabilities = [_probabilities(c, m) for c, m in zip(calibrators, (gv_a, gv_b))]
    rows = {"union_gv": summarise_scores(scores["union"]["union_gv"], relevant),
            "sum_gv": summarise_scores(gv_sum, relevant)}
    combinations = {}
    for combination in COMBINATIONS:
        combined = combine(*probabilities, combination)
        summary, curves = summarise_scores(_with_tie_break(combined, gv_sum), relevant)
        plain, _ = summarise_scores(combined, relevant)
        keys = ("map", "p_at_1", "r_precision")
        combinations[combination] = {**{k: summary[k] for k in keys},
                                     "without_tie_break": {k: plain[k] for k in keys}}
        if combination == KEPT_COMBINATION:
            rows["calibrated_gv"] = (summary, curves)
    calibration = {"split": conf.calibration_split, "surfaces": len(calibration_surfaces),
                   "surface_ids": sorted(calibration_surfaces), "photos": n_cal,
                   "pairs": int(valid.sum()), "same_surface_pairs": int(cal_same[valid].sum()),
                   "steps": {setup.name: {"scores": c.X_thresholds_.tolist(), "probabilities": c.y_thresholds_.tolist()}
                             for setup, c in zip(setups, calibrators)}}
    gaps = {setups[0].name: score_gap(gv_a, relevant), setups[1].name: score_gap(gv_b, relevant),
            "sum_gv": score_gap(gv_sum, relevant), "union_gv": score_gap(scores["union"]["union_gv"], relevant)}
    return {"descriptor": name, "rows": rows, "calibration": calibration, "combinations": combinations,
            "kept": KEPT_COMBINATION, "score_gaps": gaps}
