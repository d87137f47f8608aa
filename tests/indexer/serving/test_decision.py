"""The decision on a query's ranked trees: novel below the threshold, ambiguous when the
second-best other tree is within the minimum margin, else the best tree — and where the margin
comes from (the calibration record, or the default)."""

from __future__ import annotations

import json

import pytest

from indexer.serving.defaults import DEFAULT_THRESHOLD, SURFACE_PHOTOS
from indexer.serving.thresholds import DEFAULT_MIN_MARGIN, ThresholdLookup, decide, save_threshold
from indexer.store.database import Store

MODEL = "sift:opencv-4"


def test_below_the_threshold_is_novel_whatever_the_margin():
    decision = decide([20, 2], threshold=35, min_margin=10)
    assert decision.novel and not decision.ambiguous
    assert decision.margin == 18


def test_no_candidate_is_novel_without_a_margin():
    assert decide([], threshold=35, min_margin=10) == (True, False, None)


def test_a_tie_above_the_threshold_is_ambiguous_not_novel():
    decision = decide([80, 80, 3], threshold=35, min_margin=10)
    assert not decision.novel and decision.ambiguous
    assert decision.margin == 0


def test_a_near_tie_is_ambiguous_and_a_clear_lead_names_the_tree():
    assert decide([80, 71], threshold=35, min_margin=10).ambiguous  # 9 < 10
    clear = decide([80, 70], threshold=35, min_margin=10)  # 10 = the minimum: one tree
    assert not clear.novel and not clear.ambiguous


def test_a_single_tree_leads_by_its_whole_score():
    decision = decide([40], threshold=35, min_margin=10)
    assert decision.margin == 40 and not decision.ambiguous and not decision.novel


@pytest.fixture
def store(tmp_path):
    store = Store(f"sqlite:///{tmp_path / 'barkid.sqlite'}", tmp_path)
    yield store
    store.dispose()


def test_the_margin_is_read_from_the_calibration_record(store):
    lookup = ThresholdLookup(store)
    settings = lookup.settings(override=None, gv_alpha=10, gv_rho=0.2, descriptor_model=MODEL)
    assert (settings.threshold, settings.min_margin) == (DEFAULT_THRESHOLD, DEFAULT_MIN_MARGIN)
    assert (settings.threshold_source, settings.margin_source) == ("default", "default")
    save_threshold(store, 41.0, {"gv_alpha": 10, "gv_rho": 0.2, "descriptor_model": MODEL, "min_margin": 17.0,
                                 "surface_photos": SURFACE_PHOTOS})
    settings = lookup.settings(override=None, gv_alpha=10, gv_rho=0.2, descriptor_model=MODEL)
    assert settings == (41.0, "calibrated", 17.0, "calibrated")
    # an explicit threshold setting leaves the calibrated margin in force
    assert lookup.settings(override=50.0, gv_alpha=10, gv_rho=0.2, descriptor_model=MODEL) == (
        50.0, "setting", 17.0, "calibrated")


def test_a_record_without_a_margin_or_for_another_model_gives_the_default_margin(store):
    lookup = ThresholdLookup(store)
    save_threshold(store, 41.0, {"gv_alpha": 10, "gv_rho": 0.2, "descriptor_model": MODEL,
                                 "surface_photos": SURFACE_PHOTOS})
    settings = lookup.settings(override=None, gv_alpha=10, gv_rho=0.2, descriptor_model=MODEL)
    assert (settings.threshold_source, settings.min_margin, settings.margin_source) == (
        "calibrated", DEFAULT_MIN_MARGIN, "default")
    save_threshold(store, 41.0, {"gv_alpha": 10, "gv_rho": 0.2, "descriptor_model": "deepbark-int8:0123456789ab",
                                 "min_margin": 17.0, "surface_photos": SURFACE_PHOTOS})
    settings = lookup.settings(override=None, gv_alpha=10, gv_rho=0.2, descriptor_model=MODEL)
    assert settings == (DEFAULT_THRESHOLD, "default", DEFAULT_MIN_MARGIN, "default")
    assert json.loads(store.get_setting("threshold")) == 41.0  # nothing is rewritten by reading


def test_a_record_made_when_trees_scored_by_their_best_photo_does_not_apply(store):
    lookup = ThresholdLookup(store)
    save_threshold(store, 41.0, {"gv_alpha": 10, "gv_rho": 0.2, "descriptor_model": MODEL, "min_margin": 17.0})
    assert lookup.settings(override=None, gv_alpha=10, gv_rho=0.2, descriptor_model=MODEL) == (
        DEFAULT_THRESHOLD, "default", DEFAULT_MIN_MARGIN, "default")
    save_threshold(store, 41.0, {"gv_alpha": 10, "gv_rho": 0.2, "descriptor_model": MODEL, "min_margin": 17.0,
                                 "surface_photos": SURFACE_PHOTOS})
    assert lookup.settings(override=None, gv_alpha=10, gv_rho=0.2, descriptor_model=MODEL) == (
        41.0, "calibrated", 17.0, "calibrated")
