"""The novel-surface threshold: chosen from scores for a target false-accept rate, stored in the
settings table, and then used (and reported) by identifications."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from indexer.core.signatures import SIGNATURE_PRESETS, make_backend
from indexer.core.vocabulary import train_vocabulary
from indexer.pipeline.calibrate import (
    VALIDATION_SOURCE,
    Calibration,
    calibrate,
    store_calibration,
    threshold_from_scores,
)
from indexer.serving.defaults import (
    DEFAULT_THRESHOLD,
    GV_SIMILARITY_TOLERANCE,
    QUERY_MAX_SIDE,
    SURFACE_PHOTOS,
    THESIS_GV_ALPHA,
    THESIS_GV_RHO,
)
from indexer.serving.identifier import Identifier
from indexer.store.bow_index import BowIndex
from indexer.store.database import SETTING_THRESHOLD_INFO, Store


def test_threshold_meets_the_target_rate_on_given_scores():
    negatives = np.arange(100)  # 0..99: at most 1 of 100 may reach the threshold
    positives = np.arange(50, 300)
    calibration = threshold_from_scores(positives, negatives, 0.01)
    assert calibration.threshold == 99
    assert calibration.false_accept_rate == pytest.approx(0.01)
    assert calibration.true_accept_rate == pytest.approx(np.mean(positives >= 99))
    assert (calibration.positives, calibration.negatives) == (250, 100)


def test_threshold_meets_the_rate_inside_the_gap_it_leaves():
    rng = np.random.default_rng(0)
    negatives = rng.poisson(4, 500)  # GV scores of unrelated surfaces: small integers
    positives = rng.poisson(40, 200)
    for target in (0.0, 0.01, 0.05, 0.2):
        calibration = threshold_from_scores(positives, negatives, target)
        t = calibration.threshold
        assert t == int(t)  # integer GV scores give an integer threshold
        assert np.mean(negatives >= t) <= target
        allowed = int(np.floor(target * len(negatives)))
        rejected = np.sort(negatives)[::-1][allowed]  # must be rejected for the rate
        assert rejected < t <= positives[positives > rejected].min()
        assert calibration.true_accept_rate == pytest.approx(np.mean(positives > rejected))
        assert calibration.false_accept_rate == pytest.approx(np.mean(negatives >= t))


def test_zero_rate_rejects_every_negative():
    calibration = threshold_from_scores([30, 40, 50], [0, 3, 12, 12], 0.0)
    assert calibration.threshold == 20  # ceil(sqrt(13 * 30)): margin on both sides of the gap
    assert calibration.false_accept_rate == 0.0
    assert calibration.true_accept_rate == 1.0
    assert threshold_from_scores([5], [7, 2], 0.0).threshold == 8  # even with no positive above
    assert threshold_from_scores([0.5], [0.25, 0.75], 0.0).threshold == pytest.approx(0.75)  # real scores
    assert threshold_from_scores([0.5], [0.25, 0.75], 0.0).false_accept_rate == 0.0
    assert threshold_from_scores([0.8], [0.2, 0.1], 0.0).threshold == pytest.approx(0.4)  # sqrt(0.2 * 0.8)


def test_bad_scores_are_refused():
    with pytest.raises(ValueError):
        threshold_from_scores([], [1, 2], 0.01)
    with pytest.raises(ValueError):
        threshold_from_scores([1], [1, 2], 1.5)
    with pytest.raises(ValueError):
        threshold_from_scores([1, float("nan")], [1, 2], 0.01)


@pytest.fixture
def identifier(tmp_path) -> Identifier:
    """A real store and SIFT identifier with a tiny vocabulary (nothing enrolled)."""
    store = Store(f"sqlite:///{tmp_path / 'barkid.sqlite'}", tmp_path)
    backend = make_backend("sift")
    rng = np.random.default_rng(0)
    vocabulary = train_vocabulary([rng.integers(0, 256, (300, 128)).astype(np.float32)], k=16,
                                  descriptor_model=backend.model_id)
    yield Identifier(store, backend, SIGNATURE_PRESETS["sift"], vocabulary, BowIndex(16, store.index_path))
    store.dispose()


def test_stored_threshold_is_used_by_identification(identifier):
    assert identifier.current_threshold() == (DEFAULT_THRESHOLD, "default")
    calibration = replace(threshold_from_scores([20, 30, 40], [0, 1, 2, 9], 0.01), gv_alpha=identifier.gv_alpha,
                          surface_photos=SURFACE_PHOTOS, similarity_tolerance=identifier.similarity_tolerance,
                          gv_rho=identifier.gv_rho, descriptor_model=identifier.descriptor_model,
                          query_max_side=identifier.query_conf.max_side, prefilter=identifier.prefilter, vote_space=identifier.vote_space)
    store_calibration(identifier.store, calibration)
    assert identifier.current_threshold() == (calibration.threshold, "calibrated")
    info = identifier.store.get_json_setting(SETTING_THRESHOLD_INFO)
    assert Calibration(**{k: v for k, v in info.items() if k != "time"}) == calibration
    identifier.threshold_override = 3.0  # an explicit setting wins over the calibration
    assert identifier.current_threshold() == (3.0, "setting")


def test_nothing_enrolled_means_novel_with_the_threshold_reported(identifier):
    rng = np.random.default_rng(1)
    photo = cv2.GaussianBlur(rng.integers(0, 256, (300, 400), dtype=np.uint8), (0, 0), 2)
    result = identifier.identify(cv2.imencode(".png", photo)[1].tobytes(), log=False)
    assert result.novel and result.candidates == []
    assert (result.threshold, result.threshold_source) == (DEFAULT_THRESHOLD, "default")


def test_a_threshold_calibrated_for_other_gv_settings_or_model_is_not_used(identifier):
    calibration = replace(threshold_from_scores([20, 30, 40], [0, 1, 2, 9], 0.01),
                          surface_photos=SURFACE_PHOTOS, similarity_tolerance=identifier.similarity_tolerance,
                          query_max_side=identifier.query_conf.max_side, prefilter=identifier.prefilter, vote_space=identifier.vote_space)
    # a record without GV settings counts as made with the thesis's GV
    store_calibration(identifier.store, calibration)
    identifier.gv_alpha, identifier.gv_rho = THESIS_GV_ALPHA, THESIS_GV_RHO
    assert identifier.current_threshold() == (calibration.threshold, "calibrated")
    identifier.gv_alpha, identifier.gv_rho = 10, 0.2  # fewer agreeing neighbours: another score scale
    assert identifier.current_threshold() == (DEFAULT_THRESHOLD, "default")
    store_calibration(identifier.store, replace(calibration, gv_alpha=10, gv_rho=0.2,
                                                descriptor_model=identifier.descriptor_model))
    assert identifier.current_threshold() == (calibration.threshold, "calibrated")
    identifier.gv_rho = 0.3
    assert identifier.current_threshold() == (DEFAULT_THRESHOLD, "default")
    identifier.gv_rho = 0.2
    store_calibration(identifier.store, replace(calibration, gv_alpha=10, gv_rho=0.2,
                                                descriptor_model="deepbark-int8:0123456789ab"))
    assert identifier.current_threshold() == (DEFAULT_THRESHOLD, "default")


def test_a_threshold_calibrated_without_the_similarity_check_is_not_used_with_it(identifier):
    """GV's count and the similarity check's count are other scales: a record without
    `similarity_tolerance` was made on GV's count alone."""
    assert identifier.similarity_tolerance == GV_SIMILARITY_TOLERANCE
    calibration = replace(threshold_from_scores([20, 30, 40], [0, 1, 2, 9], 0.01), gv_alpha=identifier.gv_alpha,
                          surface_photos=SURFACE_PHOTOS, gv_rho=identifier.gv_rho,
                          descriptor_model=identifier.descriptor_model, query_max_side=identifier.query_conf.max_side,
                          prefilter=identifier.prefilter, vote_space=identifier.vote_space)
    store_calibration(identifier.store, calibration)
    assert identifier.current_threshold() == (DEFAULT_THRESHOLD, "default")
    identifier.similarity_tolerance = None  # the check turned off: the record fits
    assert identifier.current_threshold() == (calibration.threshold, "calibrated")
    identifier.similarity_tolerance = 0.05
    store_calibration(identifier.store, replace(calibration, similarity_tolerance=GV_SIMILARITY_TOLERANCE))
    assert identifier.current_threshold() == (DEFAULT_THRESHOLD, "default")  # another tolerance
    identifier.similarity_tolerance = GV_SIMILARITY_TOLERANCE
    assert identifier.current_threshold() == (calibration.threshold, "calibrated")


def test_a_threshold_calibrated_at_another_query_working_size_is_not_used(identifier):
    """A query detected at another working size gets other match counts; a record without a
    query working size was made with queries at the signature's own (1,600 px)."""
    assert identifier.signature_conf.max_side == 1600 and identifier.query_conf.max_side == QUERY_MAX_SIDE < 1600
    calibration = replace(threshold_from_scores([20, 30, 40], [0, 1, 2, 9], 0.01), gv_alpha=identifier.gv_alpha,
                          surface_photos=SURFACE_PHOTOS, similarity_tolerance=identifier.similarity_tolerance,
                          gv_rho=identifier.gv_rho, descriptor_model=identifier.descriptor_model,
                          prefilter=identifier.prefilter, vote_space=identifier.vote_space)
    store_calibration(identifier.store, calibration)  # query_max_side None: made at 1,600 px
    assert identifier.current_threshold() == (DEFAULT_THRESHOLD, "default")
    identifier.query_max_side = None  # queries at the signature's working size, as the record was made
    assert identifier.query_conf.max_side == 1600
    assert identifier.current_threshold() == (calibration.threshold, "calibrated")
    identifier.query_max_side = QUERY_MAX_SIDE
    store_calibration(identifier.store, replace(calibration, query_max_side=QUERY_MAX_SIDE))
    assert identifier.current_threshold() == (calibration.threshold, "calibrated")
    identifier.query_max_side = 960
    assert identifier.current_threshold() == (DEFAULT_THRESHOLD, "default")
    identifier.query_max_side = QUERY_MAX_SIDE


def test_a_threshold_calibrated_under_the_other_prefilter_is_not_used(identifier):
    calibration = replace(threshold_from_scores([20, 30, 40], [0, 1, 2, 9], 0.01), gv_alpha=identifier.gv_alpha,
                          surface_photos=SURFACE_PHOTOS, similarity_tolerance=identifier.similarity_tolerance,
                          gv_rho=identifier.gv_rho, descriptor_model=identifier.descriptor_model,
                          query_max_side=identifier.query_conf.max_side, prefilter="bow")
    store_calibration(identifier.store, calibration)
    assert identifier.prefilter == "votes"
    assert identifier.current_threshold() == (DEFAULT_THRESHOLD, "default")  # bow's scores lack the vote check
    store_calibration(identifier.store, replace(calibration, prefilter="votes", vote_space=identifier.vote_space, gallery_images=10))
    assert identifier.current_threshold() == (calibration.threshold, "calibrated")
    status = identifier.status()
    assert status["calibrated_gallery_images"] == 10
    assert status["calibration_stale"] == (not 5 <= status["indexed_images"] <= 20)


def test_a_threshold_calibrated_with_votes_in_another_space_is_not_used(identifier):
    calibration = replace(threshold_from_scores([20, 30, 40], [0, 1, 2, 9], 0.01), gv_alpha=identifier.gv_alpha,
                          surface_photos=SURFACE_PHOTOS, similarity_tolerance=identifier.similarity_tolerance,
                          gv_rho=identifier.gv_rho, descriptor_model=identifier.descriptor_model,
                          query_max_side=identifier.query_conf.max_side, prefilter="votes")
    assert identifier.vote_space == "rootsift"  # SIFT's rows vote in RootSIFT's space
    store_calibration(identifier.store, calibration)  # a votes record without a space: the rows as stored
    assert identifier.current_threshold() == (DEFAULT_THRESHOLD, "default")
    store_calibration(identifier.store, replace(calibration, vote_space="rootsift"))
    assert identifier.current_threshold() == (calibration.threshold, "calibrated")


def test_a_threshold_calibrated_under_another_check_model_is_not_used(identifier):
    calibration = replace(threshold_from_scores([20, 30, 40], [0, 1, 2, 9], 0.01), gv_alpha=identifier.gv_alpha,
                          surface_photos=SURFACE_PHOTOS, similarity_tolerance=identifier.similarity_tolerance,
                          gv_rho=identifier.gv_rho, descriptor_model=identifier.descriptor_model,
                          query_max_side=identifier.query_conf.max_side, prefilter=identifier.prefilter, vote_space=identifier.vote_space)
    store_calibration(identifier.store, calibration)  # a record without a model: the similarity's
    assert identifier.current_threshold() == (calibration.threshold, "calibrated")
    identifier.check_model = "affine"
    assert identifier.current_threshold() == (DEFAULT_THRESHOLD, "default")
    store_calibration(identifier.store, replace(calibration, check_model="affine"))
    assert identifier.current_threshold() == (calibration.threshold, "calibrated")
    identifier.check_model = "similarity"


def test_a_calibration_records_its_source_and_its_positives_scores_for_the_gallery_recalibration(identifier, tmp_path):
    """`barkid calibrate` keeps the positives' two best tree scores (p, 2) and says where the
    record came from: the gallery's recalibration places its threshold against those positives."""
    photos = []
    for seed in range(3):
        path = tmp_path / f"photo-{seed}.png"
        rng = np.random.default_rng(seed)
        cv2.imwrite(str(path), cv2.GaussianBlur(rng.integers(0, 256, (300, 400), dtype=np.uint8), (0, 0), 2))
        photos.append(path)
    calibration = calibrate(identifier, photos[:2], photos[2:], 0.01, progress=False)
    info = identifier.store.get_json_setting(SETTING_THRESHOLD_INFO)
    assert calibration.source == info["source"] == VALIDATION_SOURCE
    assert np.asarray(info["positive_scores"]).shape == (2, 2)  # nothing enrolled: every score 0
    assert info["positive_scores"] == calibration.positive_scores == [[0.0, 0.0], [0.0, 0.0]]
