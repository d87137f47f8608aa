"""A fusion companion's plan: which candidates its GV verifies, what a calibration records of it,
and what /readyz shows of it."""

from __future__ import annotations

import pytest

from indexer.serving.companion import CompanionPlan, companion_record_applies, companion_status, shortlist
from indexer.serving.thresholds import calibration_applies


def test_the_shortlist_is_sift_s_best_candidates_ties_in_prefilter_order():
    assert shortlist([3, 5, 5, 1, 9], 3) == [4, 1, 2]
    assert shortlist([3, 5, 5, 1, 9], None) == [4, 1, 2, 0, 3]
    assert shortlist([2, 2], 5) == [0, 1]


@pytest.mark.parametrize("limits", [{"keypoints": 0}, {"shortlist": -1}, {"keypoints": 1.5}, {"shortlist": True}])
def test_companion_limits_are_positive_integers_or_none(limits):
    with pytest.raises(ValueError, match="positive integer"):
        CompanionPlan(**limits)


def test_a_calibration_records_the_limits_that_change_scores_and_not_the_thread():
    assert CompanionPlan().record() is None
    assert CompanionPlan(thread=True).record() is None
    assert CompanionPlan(150, 10, True).record() == {"keypoints": 150, "shortlist": 10}
    assert CompanionPlan(shortlist=10).record() == {"shortlist": 10}


def test_a_calibration_applies_only_to_the_companion_limits_it_was_made_with():
    limited = CompanionPlan(150, 10)
    made = {"gv_alpha": 10, "gv_rho": 0.2, "descriptor_model": "sift:x+deepbark-int8:y", "surface_photos": 2}
    assert calibration_applies(made, gv_alpha=10, gv_rho=0.2, descriptor_model="sift:x+deepbark-int8:y",
                               companion=CompanionPlan(thread=True))
    assert not calibration_applies(made, gv_alpha=10, gv_rho=0.2, descriptor_model="sift:x+deepbark-int8:y",
                                   companion=limited)
    assert calibration_applies(made | {"companion": limited.record()}, gv_alpha=10, gv_rho=0.2,
                               descriptor_model="sift:x+deepbark-int8:y", companion=CompanionPlan(150, 10, True))
    assert companion_record_applies(None, None) and not companion_record_applies({"shortlist": 10}, None)


def test_readiness_shows_the_plan_of_a_served_companion_only():
    assert companion_status(CompanionPlan(150, 10, True), "deepbark-int8:abc") == {
        "keypoints": 150, "shortlist": 10, "thread": True}
    assert companion_status(CompanionPlan(150, 10, True), None) is None
