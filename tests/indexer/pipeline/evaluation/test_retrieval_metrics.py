"""Metrics pinned to the thesis's worked examples (§1.10, Tables 1.4–1.6).

The example of Figures 1.14 / 1.15 has 16 scores, 4 relevant, the relevant ones at ranks
1, 3, 4 and 5. The figure's individual numbers are not in the text; the thresholds of Table 1.4
(29, 24, 21, 16, 12) cut the ranking after ranks 1, 3, 4, 7 and 10, so any scores in that
order reproduce the tables. The ones below are such scores, given in an unsorted order.
"""

import json

import numpy as np
import pytest

from indexer.pipeline.evaluation import retrieval_metrics

# (score, relevant), ranked: 31 R, 27 N, 25 R, 22 R, 20 R, 18 N, 17 N, 15 N, 14 N, 13 N, then 6 N below 12.
EXAMPLE = [(22, True), (11, False), (27, False), (15, False), (31, True), (4, False), (18, False), (13, False),
           (20, True), (8, False), (25, True), (2, False), (14, False), (10, False), (17, False), (6, False)]
SCORES = np.array([s for s, _ in EXAMPLE], float)
RELEVANT = np.array([r for _, r in EXAMPLE])


def test_example_reproduces_the_confusion_matrices_and_metrics_of_table_1_4():
    c = retrieval_metrics.confusion_counts(SCORES, RELEVANT, thresholds=[29, 24, 21, 16, 12])
    # Table 1.4, confusion matrix [[TP, FP], [FN, TN]] per threshold.
    assert c.tp.tolist() == [1, 2, 3, 4, 4]
    assert c.fp.tolist() == [0, 1, 1, 3, 6]
    assert c.fn.tolist() == [3, 2, 1, 0, 0]
    assert c.tn.tolist() == [12, 11, 11, 9, 6]
    np.testing.assert_allclose(c.precision, [1.000, 0.667, 0.750, 0.571, 0.400], atol=5e-4)
    np.testing.assert_allclose(c.recall, [0.250, 0.500, 0.750, 1.000, 1.000], atol=5e-4)
    np.testing.assert_allclose(c.f1, [0.400, 0.571, 0.750, 0.727, 0.571], atol=5e-4)
    # The thesis prints FPR 0.333 at threshold 16, but its own counts there (FP 3, TN 9) give
    # 3 / 12 = 0.25 by eq. 1.10; every other column matches eq. 1.10, so 0.333 is a typo.
    np.testing.assert_allclose(c.fpr, [0.000, 0.083, 0.083, 0.250, 0.500], atol=5e-4)
    np.testing.assert_array_equal(c.tpr, c.recall)


def test_example_reproduces_table_1_5_os_pr_points_and_ap():
    recall, precision = retrieval_metrics.os_pr_curve(SCORES, RELEVANT)
    np.testing.assert_allclose(precision, [1.000, 0.667, 0.750, 0.800], atol=5e-4)  # at K = 1, 3, 4, 5
    np.testing.assert_allclose(recall, [0.25, 0.50, 0.75, 1.00])
    assert retrieval_metrics.average_precision(SCORES, RELEVANT) == pytest.approx(0.804, abs=5e-4)


def test_example_reproduces_table_1_6_precision_and_recall_at_k():
    expected = {1: (1.000, 0.250), 2: (0.500, 0.250), 4: (0.750, 0.750), 5: (0.800, 1.000), 10: (0.400, 1.000)}
    for k, (p, r) in expected.items():
        assert retrieval_metrics.precision_at_k(SCORES, RELEVANT, k) == pytest.approx(p, abs=5e-4), k
        assert retrieval_metrics.recall_at_k(SCORES, RELEVANT, k) == pytest.approx(r, abs=5e-4), k
    assert retrieval_metrics.r_precision(SCORES, RELEVANT) == 0.75  # "3/4 = 0.75" in the R-Precision text
    assert retrieval_metrics.precision_at_1(SCORES, RELEVANT) == 1.0


def test_example_roc_auc_is_the_probability_a_relevant_score_beats_a_non_relevant_one():
    fpr, tpr, thresholds = retrieval_metrics.roc_curve(SCORES, RELEVANT)
    assert (fpr[0], tpr[0], thresholds[0]) == (0.0, 0.0, np.inf)
    assert (fpr[-1], tpr[-1]) == (1.0, 1.0)
    # Relevant at ranks 1, 3, 4, 5 beat 12, 11, 11, 11 of the 12 non-relevant scores: 45 / 48.
    assert retrieval_metrics.roc_auc(SCORES, RELEVANT) == pytest.approx(45 / 48)
    # Table 1.4 lists 5 thresholds; the best over all of them is at score 20 (TP 4, FP 1).
    best = retrieval_metrics.best_f1(SCORES, RELEVANT)
    assert (best.threshold, best.precision, best.recall) == (20.0, 0.8, 1.0)
    assert best.f1 == pytest.approx(8 / 9)


def test_us_pr_curve_walks_the_distinct_scores_from_the_top():
    recall, precision, thresholds = retrieval_metrics.us_pr_curve(SCORES, RELEVANT)
    assert thresholds.tolist() == sorted(SCORES.tolist(), reverse=True)
    assert (recall[0], precision[0]) == (0.25, 1.0)
    assert (recall[-1], precision[-1]) == (1.0, 0.25)


def test_tied_scores_are_ranked_pessimistically_by_default_and_stably_on_request():
    scores = np.array([5.0, 3.0, 3.0, 3.0, 1.0])
    relevant = np.array([False, True, False, False, False])
    assert retrieval_metrics.ranked_relevance(scores, relevant).tolist() == [False, False, False, True, False]
    assert retrieval_metrics.ranked_relevance(scores, relevant, ties="stable").tolist() == [False, True, False, False, False]
    assert retrieval_metrics.average_precision(scores, relevant) == 0.25
    assert retrieval_metrics.average_precision(scores, relevant, ties="stable") == 0.5
    # All-zero GV scores: the relevant image does not win by being first in the database.
    zeros, first = np.zeros(4), np.array([True, False, False, False])
    assert retrieval_metrics.precision_at_1(zeros, first) == 0.0
    # Tied scores move together across a threshold: AUC counts a tie as one half.
    assert retrieval_metrics.roc_auc([1.0, 1.0], [True, False]) == 0.5


def test_summarise_gives_json_ready_means_stds_and_pooled_numbers():
    perfect = (np.array([9.0, 8.0, 1.0, 0.0]), np.array([True, True, False, False]))
    swapped = (np.array([9.0, 8.0, 7.0, 0.0]), np.array([False, True, True, False]))
    summary = retrieval_metrics.summarise([perfect[0], swapped[0]], [perfect[1], swapped[1]])
    json.dumps(summary)  # plain floats and ints only
    assert summary["n_queries"] == 2 and summary["n_scores"] == 8 and summary["n_relevant"] == 4
    assert summary["p_at_1"] == 0.5 and summary["p_at_1_std"] == 0.5
    assert summary["r_precision"] == pytest.approx(0.75) and summary["r_precision_std"] == pytest.approx(0.25)
    ap_swapped = (1 / 2 + 2 / 3) / 2
    assert summary["map"] == pytest.approx((1 + ap_swapped) / 2)
    assert summary["recall_at_25"] == 1.0
    # Pooled: relevant {9, 8, 8, 7} against non-relevant {1, 0, 9, 0}: 12 pairs won, 1 tied, of 16.
    assert summary["auc"] == pytest.approx(12.5 / 16)
    assert summary["best_f1"] == pytest.approx(retrieval_metrics.best_f1([9, 8, 1, 0, 9, 8, 7, 0],
                                                               [1, 1, 0, 0, 0, 1, 1, 0]).f1)
    assert summary["ties"] == "pessimistic"


def test_mean_os_pr_curve_averages_precision_of_the_rth_relevant_item():
    perfect = (np.array([9.0, 8.0, 1.0, 0.0]), np.array([True, True, False, False]))
    swapped = (np.array([9.0, 8.0, 7.0, 0.0]), np.array([False, True, True, False]))
    levels, precision = retrieval_metrics.mean_os_pr_curve([perfect[0], swapped[0]], [perfect[1], swapped[1]])
    np.testing.assert_allclose(levels, [0.5, 1.0])
    np.testing.assert_allclose(precision, [(1 + 1 / 2) / 2, (1 + 2 / 3) / 2])
    with pytest.raises(ValueError, match="recall_levels"):
        retrieval_metrics.mean_os_pr_curve([perfect[0], SCORES], [perfect[1], RELEVANT])


def test_threshold_for_false_accept_rate_rejects_all_but_the_allowed_negatives():
    negatives = np.arange(100, dtype=float)  # 0 .. 99
    positives = np.array([50.0, 98.5, 99.0, 120.0])
    choice = retrieval_metrics.choose_threshold(positives, negatives, rate=0.01)
    # One negative (99) may pass: the threshold is the smallest observed score above 98.
    assert choice.threshold == 98.5
    assert choice.false_accept_rate == 0.01 and choice.true_accept_rate == 0.75
    assert retrieval_metrics.threshold_for_false_accept_rate(positives, negatives, 0.01) == 98.5
    zero = retrieval_metrics.choose_threshold(positives, negatives, rate=0.0)
    assert zero.threshold == 120.0 and zero.false_accept_rate == 0.0 and zero.true_accept_rate == 0.25
    # Integer GV counts stay integers; with no score above the bound the threshold is just above it.
    assert retrieval_metrics.threshold_for_false_accept_rate([3, 7], [0, 0, 1, 5], 0.0) == 7.0
    above = retrieval_metrics.threshold_for_false_accept_rate([1.0], [2.0, 3.0], 0.0)
    assert 3.0 < above < 3.0001
    assert retrieval_metrics.choose_threshold([1.0], [2.0, 3.0], 1.0).threshold == 1.0


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="no relevant"):
        retrieval_metrics.average_precision([1.0, 2.0], [False, False])
    with pytest.raises(ValueError, match="shape"):
        retrieval_metrics.precision_at_k([1.0, 2.0], [True], 1)
    with pytest.raises(ValueError, match="NaN"):
        retrieval_metrics.average_precision([np.nan, 1.0], [True, False])
    with pytest.raises(ValueError, match="K must"):
        retrieval_metrics.precision_at_k(SCORES, RELEVANT, 0)
    with pytest.raises(ValueError, match="ties"):
        retrieval_metrics.ranked_relevance(SCORES, RELEVANT, ties="optimistic")
    with pytest.raises(ValueError, match="query 1"):
        retrieval_metrics.summarise([SCORES, np.zeros(3)], [RELEVANT, np.zeros(3, bool)])
    with pytest.raises(ValueError, match="rate"):
        retrieval_metrics.choose_threshold([1.0], [0.0], rate=1.5)
    with pytest.raises(ValueError, match="boolean"):
        retrieval_metrics.ranked_relevance([1.0, 2.0], [0.5, 1.0])
