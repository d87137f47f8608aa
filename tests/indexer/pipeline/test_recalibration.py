"""The threshold recalibrated from the gallery's own impostor scores: on a real rendered gallery
(`synth_small`'s crops enrolled through `Identifier.enroll_images`, real SQLite, FAISS votes,
SIFT), the fit's precedence over a validation-set record, and the record written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from indexer.core.naming import DISTRACTOR_DIR, is_photo
from indexer.core.signatures import make_backend
from indexer.pipeline.calibrate import VALIDATION_SOURCE, threshold_from_scores
from indexer.pipeline.demo import demo_signature_conf
from indexer.pipeline.enroll import train_vocabulary_from
from indexer.pipeline.photos import crop_synth_dataset, discover_photos
from indexer.pipeline.recalibration import (
    GALLERY_SOURCE,
    RECORDS_DIR,
    above_tail,
    fit,
    gallery_photos,
    impostor_scores,
    recalibrate,
    sample_photos,
)
from indexer.serving.catalogue_edits import get_or_create_surface, get_or_create_tree
from indexer.serving.defaults import DEFAULT_THRESHOLD
from indexer.serving.enrollment import PhotoToEnroll
from indexer.serving.identifier import Identifier
from indexer.serving.thresholds import DEFAULT_MIN_MARGIN, save_threshold
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.database import SETTING_THRESHOLD, SETTING_THRESHOLD_INFO, Store

PHOTOS_PER_SURFACE = 4
TREES = 12  # 6 surfaces and 6 distractors


@pytest.fixture(scope="module")
def gallery(synth_small, tmp_path_factory) -> Identifier:
    """Every surface of `synth_small` (4 photos each) and its 6 distractors, each a tree of its
    own, enrolled with SIFT and the vote pre-filter: 12 trees, 30 photos."""
    root = tmp_path_factory.mktemp("recalibration")
    crops = crop_synth_dataset(synth_small, root / "crops", progress=False)
    items = discover_photos(crops, progress=False)
    store = Store(f"sqlite:///{root / 'data' / 'barkid.sqlite'}", root / "data")
    backend = make_backend("sift")
    conf = demo_signature_conf("sift")
    save_vocabulary(store, train_vocabulary_from(items[::3], backend, conf, k=64, progress=False),
                    signature_conf=conf)
    identifier = Identifier.open(store, descriptor="sift", prefilter="votes")
    by_surface: dict[str, list[Path]] = {}
    for item in items:
        by_surface.setdefault(item.surface_label, []).append(item.path)
    for number, path in enumerate(sorted(p for p in (crops / DISTRACTOR_DIR).iterdir() if is_photo(p))):
        by_surface[f"distractor-{number}"] = [path]
    for surface, photos in sorted(by_surface.items()):
        with store.session() as session:  # each surface a tree of its own
            surface_id = get_or_create_surface(session, get_or_create_tree(session, surface), surface).id
        identifier.enroll_images(surface_id, [PhotoToEnroll(p.read_bytes(), p.name) for p in photos[:PHOTOS_PER_SURFACE]])
    return identifier


def _validation_record(identifier: Identifier, threshold: float, positives: list[list[float]]) -> dict:
    """A record as `barkid calibrate` stores it for this identifier (`calibrate`'s fields)."""
    return {"threshold": threshold, "target_false_accept_rate": 0.01, "min_margin": 10.0,
            "descriptor_model": identifier.scoring_model, "gv_alpha": identifier.gv_alpha,
            "gv_rho": identifier.gv_rho, "query_max_side": identifier.query_conf.max_side, "surface_photos": 2,
            "similarity_tolerance": identifier.similarity_tolerance, "prefilter": identifier.prefilter,
            "vote_space": identifier.vote_space,
            "check_model": identifier.check_model, "gallery_images": 10, "source": VALIDATION_SOURCE,
            "positive_scores": positives}


def test_a_sample_takes_one_photo_per_tree_with_a_stored_file(gallery):
    ids, trees, photos = gallery_photos(gallery.store, gallery.descriptor_model, gallery.vocabulary_version)
    assert len(ids) == gallery.index.ntotal and len(np.unique(trees)) == TREES
    chosen = sample_photos(photos, 200)
    assert len(chosen) == TREES and len({p.tree_id for p in chosen}) == TREES
    assert all((gallery.store.data_dir / p.path).is_file() for p in chosen)
    assert len(sample_photos(photos, 4)) == 4
    assert sample_photos(photos, 4, seed=1) != sample_photos(photos, 4, seed=2) or len(photos) < 5


def test_an_enrolled_photo_scores_as_an_impostor_only_with_its_own_tree_left_out(gallery):
    ids, trees, photos = gallery_photos(gallery.store, gallery.descriptor_model, gallery.vocabulary_version)
    chosen = sample_photos(photos, 200)
    impostors = impostor_scores(gallery, chosen, ids, trees)
    for photo, (best, second) in zip(chosen, impostors):
        itself = gallery.identify((gallery.store.data_dir / photo.path).read_bytes(), log=False)
        assert not itself.novel and itself.candidates[0].score > best  # its own tree, when searched
        assert best >= second
    assert impostors[:, 0].max() < DEFAULT_THRESHOLD  # other synthetic bark scores as chance does


def test_the_gallery_fit_places_the_threshold_as_barkid_calibrate_would():
    impostors = np.array([[s, max(0, s - 3)] for s in [2, 3, 5, 5, 6, 7, 8, 9, 11, 12] * 10], np.float64)
    positives = [[p, 4.0] for p in (30, 45, 60, 80)]
    base = {"threshold": 20.0, "min_margin": 19.0, "target_false_accept_rate": 0.01, "positive_scores": positives}
    own = fit(impostors, base, "replace")
    assert own["threshold"] == threshold_from_scores([30, 45, 60, 80], impostors[:, 0], 0.01).threshold
    assert own["false_accept_rate"] <= 0.01 and own["true_accept_rate"] == 1.0
    assert fit(impostors, base, "raise")["threshold"] == max(own["threshold"], 20.0)
    without = fit(impostors, None, "replace")  # no positives: just above the impostors' tail
    assert without["threshold"] == above_tail(impostors[:, 0], 0.01) == 13.0
    assert fit(impostors, None, "raise")["threshold"] == DEFAULT_THRESHOLD  # the default is never lowered
    assert fit(impostors, None, "raise")["min_margin"] >= DEFAULT_MIN_MARGIN


def test_gallery_impostors_above_the_validation_threshold_raise_it():
    impostors = np.array([[s, 1.0] for s in range(10, 110)], np.float64)  # a crowded gallery: chance up to 109
    base = {"threshold": 40.0, "min_margin": 12.0, "target_false_accept_rate": 0.01,
            "positive_scores": [[120.0, 5.0], [150.0, 8.0], [200.0, 4.0]]}
    fitted = fit(impostors, base, "raise")
    assert fitted["threshold"] > 108 and fitted["false_accept_rate"] <= 0.01
    assert fitted["base_threshold"] == 40.0 and fitted["min_margin"] >= 12.0
    with pytest.raises(ValueError):
        fit(impostors, base, "sideways")
    with pytest.raises(ValueError):
        fit(np.full((3, 2), np.nan), base)


def test_a_recalibration_serves_its_record_with_source_sample_gallery_prefilter_and_model(gallery):
    store = gallery.store
    record = recalibrate(gallery, sample=5)
    info = store.get_json_setting(SETTING_THRESHOLD_INFO)
    assert info["source"] == GALLERY_SOURCE and info["sample"] == 5
    assert info["gallery_images"] == gallery.index.ntotal and info["prefilter"] == "votes"
    assert info["descriptor_model"] == gallery.scoring_model and info["base_source"] == "default"
    assert json.loads(store.get_setting(SETTING_THRESHOLD)) == record["threshold"] == info["threshold"]
    assert len(record["impostor_scores"]) == 5 and "impostor_scores" not in info
    settings = gallery.decision_settings()
    assert settings.threshold_source == "calibrated" and settings.threshold == record["threshold"]
    status = gallery.status()
    assert status["calibration_source"] == GALLERY_SOURCE and status["calibration_stale"] is False
    kept = sorted(Path(store.data_dir, RECORDS_DIR).glob(f"*-{GALLERY_SOURCE}.json"))
    assert kept and json.loads(kept[-1].read_text()) == info


def test_each_recalibration_starts_again_from_the_validation_record_and_never_lowers_it(gallery):
    store = gallery.store
    save_threshold(store, 70.0, _validation_record(gallery, 70.0, [[90.0, 3.0]]))
    lowered = recalibrate(gallery, sample=5, precedence="replace")
    assert lowered["threshold"] < 70.0 and lowered["validation"]["threshold"] == 70.0
    raised = recalibrate(gallery, sample=5, precedence="raise")  # the base is the validation record again
    assert raised["threshold"] == 70.0 and raised["base_source"] == VALIDATION_SOURCE
    assert raised["validation"]["positive_scores"] == [[90.0, 3.0]] and "validation" not in raised["validation"]
    assert gallery.decision_settings().threshold == 70.0
