"""A served fusion (sift+deepbark) end to end: real SQLite file, real FAISS, SIFT signatures and
the shipped DeepBark int8 ONNX model described at SIFT's keypoints, on the `synth_small` crops.

EL-tree-1 and RP-tree-1 (4 surfaces) are enrolled from 3 photos per surface; two other photos
per surface are the queries.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import pytest
from sqlalchemy import select

from indexer.core.imageio import decode_image, read_image, read_mask
from indexer.core.matching import geometric_verification, putative_matches, similarity_check, spatial_neighbours
from indexer.core.signatures import compute_signature, make_backend
from indexer.core.vocabulary import train_vocabulary
from indexer.pipeline.calibrate import calibrate
from indexer.pipeline.demo import demo_signature_conf
from indexer.pipeline.photos import crop_synth_dataset, discover_photos
from indexer.serving.backends import resolve_descriptors
from indexer.serving.catalogue_edits import get_or_create_surface, get_or_create_tree
from indexer.serving.companion import COMPANION_PLAN, CompanionPlan
from indexer.serving.defaults import SURFACE_PHOTOS
from indexer.serving.identifier import Identifier
from indexer.serving.thresholds import save_threshold
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.blobs import decode_descriptors, decode_keypoints
from indexer.store.database import SETTING_THRESHOLD, SETTING_THRESHOLD_INFO, Store
from indexer.store.schema import Setting, SignatureRecord

ENROLLED_POSES = ("front_0", "front_1", "left_0")
QUERY_POSES = ("left_3", "right_3")
KNOWN_TREES = ("EL-tree-1", "RP-tree-1")


@dataclass
class FusedForest:
    store: Store
    identifier: Identifier
    queries: list  # PhotoItems of held-out photos of enrolled surfaces
    spare: list  # PhotoItems of enrolled surfaces neither enrolled nor queried
    surface_ids: dict[str, int]


def pose_of(item) -> str:
    return item.path.stem.split("_", 2)[-1]


@pytest.fixture(scope="module")
def fused(synth_small, tmp_path_factory) -> FusedForest:
    root = tmp_path_factory.mktemp("fused")
    items = discover_photos(crop_synth_dataset(synth_small, root / "crops", progress=False), progress=False)
    known = [i for i in items if i.tree_ref in KNOWN_TREES]
    enrolled = [i for i in known if pose_of(i) in ENROLLED_POSES]
    queries = [i for i in known if pose_of(i) in QUERY_POSES]
    spare = [i for i in known if pose_of(i) not in ENROLLED_POSES + QUERY_POSES]
    store = Store(f"sqlite:///{root / 'data' / 'barkid.sqlite'}", root / "data")
    served = resolve_descriptors("sift+deepbark")
    conf = demo_signature_conf("sift")
    loaded = [(i, read_image(i.path), read_mask(i.mask_path)) for i in enrolled]
    descriptors = [compute_signature(image, mask, served.backend, conf).descriptors for _, image, mask in loaded]
    save_vocabulary(store, train_vocabulary(descriptors, k=64, seed=0, descriptor_model=served.backend.model_id),
                    signature_conf=conf)
    # every keypoint's companion on every candidate: the scoring the tests below pin down
    identifier = Identifier.open(store, backend=served.backend, companion=served.companion,
                                 companion_plan=CompanionPlan())
    surface_ids: dict[str, int] = {}
    with store.session() as session:
        for item in known:
            tree = get_or_create_tree(session, item.tree_ref)
            surface_ids[item.surface_label] = get_or_create_surface(session, tree, item.surface_label).id
    with identifier.batch():
        for item, image, mask in loaded:
            identifier.enroll_image(surface_ids[item.surface_label], item.path.read_bytes(), item.path.name,
                                    image=image, mask=mask)
    yield FusedForest(store, identifier, queries, spare, surface_ids)
    store.dispose()


def rows_of(store: Store, image_id: int) -> dict[str, SignatureRecord]:
    with store.sessionmaker() as session:
        return {r.descriptor_model: r for r in session.scalars(
            select(SignatureRecord).where(SignatureRecord.image_id == image_id))}


def test_each_enrolled_photo_has_both_signatures_at_the_same_keypoints(fused):
    identifier = fused.identifier
    with fused.store.sessionmaker() as session:
        image_ids = sorted(set(session.scalars(select(SignatureRecord.image_id))))
    assert len(image_ids) == 12
    for image_id in image_ids:
        rows = rows_of(fused.store, image_id)
        assert set(rows) == {identifier.descriptor_model, identifier.maker.companion_model}
        sift, deep = rows[identifier.descriptor_model], rows[identifier.maker.companion_model]
        assert sift.n == deep.n > 40 and sift.keypoints == deep.keypoints
        assert sift.bow is not None and deep.bow is None and deep.vocabulary_version is None
        assert (sift.descriptor_cols, deep.descriptor_cols) == (128, 128)


def test_held_out_photos_identify_their_tree_by_the_fused_score(fused):
    assert len(fused.queries) == 8
    for item in fused.queries:
        result = fused.identifier.identify(item.path.read_bytes(), top_k=2, log=False)
        assert result.best is not None and result.best.tree_ref == item.tree_ref, result.to_dict(False)
        assert result.descriptor_model == fused.identifier.scoring_model
        assert "+" in result.descriptor_model


def _matches_of_both(fused, data: bytes, name: str, image_id: int):
    """Query keypoints (N, 4), the enrolled photo's keypoints, and per descriptor (SIFT, then the
    companion) its GV-verified and its mutual pairs with enrolled photo `image_id`."""
    identifier = fused.identifier
    image = decode_image(data, name=name, max_side=identifier.query_conf.max_side)
    query, companion = identifier.maker.signatures(image, None, conf=identifier.query_conf)
    neighbours = spatial_neighbours(query.keypoints, identifier.gv_alpha)
    verified, mutual = [], []
    rows = rows_of(fused.store, image_id)
    for row, descriptors in ((rows[identifier.descriptor_model], query.descriptors),
                             (rows[identifier.maker.companion_model], companion.descriptors)):
        enrolled_keypoints = decode_keypoints(row.keypoints, row.n)
        enrolled = decode_descriptors(row.descriptor_rows, row.descriptor_cols, row.descriptor_dtype,
                                      row.descriptors)
        verified.append(geometric_verification(query.keypoints, descriptors, enrolled_keypoints, enrolled,
                                               identifier.gv_alpha, identifier.gv_rho, True,
                                               neighbours_q=neighbours).pairs)
        mutual.append(putative_matches(descriptors, enrolled).pairs)
    return query.keypoints, enrolled_keypoints, verified, mutual


def test_an_image_scores_the_matches_of_both_descriptors_one_similarity_explains(fused):
    # the BoW pre-filter: under votes a photo scores the larger of this and its vote check
    identifier = Identifier.open(fused.store, backend=fused.identifier.backend, companion=fused.identifier.maker.companion,
                                 companion_plan=CompanionPlan(), prefilter="bow")
    item = fused.queries[0]
    data = item.path.read_bytes()
    best = identifier.identify(data, top_k=2, log=False).best
    kp_q, kp_db, verified, mutual = _matches_of_both(fused, data, item.path.name, best.image_id)
    assert len(verified[0]) > 0 and len(verified[1]) > 0
    kept = similarity_check(kp_q, kp_db, np.concatenate(verified), np.concatenate(mutual),
                            identifier.similarity_tolerance)
    assert best.image_score == len(kept.pairs) == len(best.matches)  # the drawn matches are the ones counted
    # matches only one descriptor found count too: the fused photo scores more than either alone
    alone = [similarity_check(kp_q, kp_db, v, m, identifier.similarity_tolerance).score
             for v, m in zip(verified, mutual)]
    assert best.image_score > max(alone)
    # SIFT's service scores the photo by its own check alone (the BoW pre-filter: votes would add
    # the larger vote check, `core.vote_check`)
    sift_alone = Identifier.open(fused.store, backend=identifier.backend, prefilter="bow").identify(
        data, top_k=2, log=False)
    assert sift_alone.best.image_id == best.image_id and sift_alone.best.image_score == alone[0]


def test_without_the_similarity_check_an_image_scores_the_sum_of_both_descriptors_verified_matches(fused):
    identifier = fused.identifier
    item = fused.queries[0]
    data = item.path.read_bytes()
    plain = Identifier.open(fused.store, backend=identifier.backend, companion=identifier.companion,
                            similarity_tolerance=None, companion_plan=CompanionPlan())
    best = plain.identify(data, top_k=2, log=False).best
    _, _, verified, _ = _matches_of_both(fused, data, item.path.name, best.image_id)
    assert best.image_score == len(verified[0]) + len(verified[1])
    assert max(map(len, verified)) <= len(best.matches) <= best.image_score  # both descriptors' pairs, once each


def test_a_calibration_made_for_sift_alone_does_not_apply_to_the_fusion(fused):
    identifier = fused.identifier
    settings = {"gv_alpha": identifier.gv_alpha, "gv_rho": identifier.gv_rho,
                "query_max_side": identifier.query_conf.max_side, "surface_photos": SURFACE_PHOTOS,
                "similarity_tolerance": identifier.similarity_tolerance, "prefilter": identifier.prefilter,
                "vote_space": identifier.vote_space}
    try:
        save_threshold(fused.store, 7.0, settings | {"descriptor_model": identifier.descriptor_model})
        assert identifier.decision_settings().threshold_source == "default"
        save_threshold(fused.store, 7.0, settings | {"descriptor_model": identifier.scoring_model})
        decision = identifier.decision_settings()
        assert (decision.threshold, decision.threshold_source) == (7.0, "calibrated")
    finally:
        with fused.store.session() as session:
            for key in (SETTING_THRESHOLD, SETTING_THRESHOLD_INFO):
                row = session.get(Setting, key)
                if row is not None:
                    session.delete(row)


def test_a_photo_enrolled_without_the_companion_is_counted_and_reindex_adds_it(fused):
    identifier = fused.identifier
    status = identifier.status()
    assert (status["descriptor"], status["companion_model"]) == ("sift+deepbark", identifier.maker.companion_model)
    assert status["images_without_companion"] == 0
    sift_alone = Identifier.open(fused.store, backend=make_backend("sift"))
    item = fused.spare[0]
    image_id = sift_alone.enroll_image(fused.surface_ids[item.surface_label], item.path.read_bytes(), item.path.name)
    assert set(rows_of(fused.store, image_id)) == {identifier.descriptor_model}
    assert identifier.status()["images_without_companion"] == 1
    counts = identifier.reindex(progress=False)
    assert counts["recomputed"] == 1 and counts["current"] == 12 and counts["missing"] == 0
    rows = rows_of(fused.store, image_id)
    assert set(rows) == {identifier.descriptor_model, identifier.maker.companion_model}
    assert rows[identifier.descriptor_model].keypoints == rows[identifier.maker.companion_model].keypoints
    assert identifier.status()["images_without_companion"] == 0
    assert identifier.index.ntotal == 13
    assert np.isfinite(identifier.identify(item.path.read_bytes(), log=False).best.score)


def test_fusion_is_a_descriptor_setting_of_the_service():
    from app.settings import Settings

    assert Settings(descriptor="sift+deepbark").descriptor == "sift+deepbark"
    with pytest.raises(ValueError):
        Settings(descriptor="deepbark+sift")


def test_a_companion_that_is_the_backend_itself_is_refused(fused):
    from indexer.serving.signature_maker import SignatureMaker

    with pytest.raises(ValueError, match="the backend itself"):
        SignatureMaker(fused.identifier.backend, fused.identifier.signature_conf, fused.identifier.vocabulary,
                       fused.identifier.backend)


def _query_signatures(fused, item, **limits):
    identifier = fused.identifier
    image = decode_image(item.path.read_bytes(), name=item.path.name, max_side=identifier.query_conf.max_side)
    return identifier.maker.signatures(image, None, conf=identifier.query_conf, **limits)


def test_the_companion_of_the_strongest_keypoints_is_the_full_companion_s_first_rows(fused):
    signature, full = _query_signatures(fused, fused.queries[0])
    _, few = _query_signatures(fused, fused.queries[0], companion_keypoints=40)
    assert len(few.descriptors) == 40 and np.array_equal(few.keypoints, signature.keypoints[:40])
    np.testing.assert_allclose(few.descriptors, full.descriptors[:40], atol=1e-5)
    with ThreadPoolExecutor(1) as pool:
        _, later = _query_signatures(fused, fused.queries[0], submit=pool.submit)
        assert isinstance(later, Future)
        np.testing.assert_array_equal(later.result().descriptors, full.descriptors)


def test_a_companion_described_on_its_own_thread_scores_as_one_described_inline(fused):
    identifier = Identifier.open(fused.store, backend=fused.identifier.backend, companion=fused.identifier.companion,
                                 companion_plan=CompanionPlan(150, 10, thread=False))
    threaded = Identifier.open(fused.store, backend=identifier.backend, companion=identifier.companion,
                               companion_plan=CompanionPlan(150, 10, thread=True))
    for item in fused.queries[:2]:
        inline, beside = (i.identify(item.path.read_bytes(), top_k=2, log=False) for i in (identifier, threaded))
        assert [(c.tree_id, c.score) for c in inline.candidates] == [(c.tree_id, c.score) for c in beside.candidates]
        assert beside.timings_ms["companion"] > 0


def test_with_a_shortlist_only_sift_s_best_candidates_get_the_companion_s_matches(fused):
    identifier = fused.identifier
    common = {"backend": identifier.backend, "similarity_tolerance": None, "prefilter": "bow"}
    sift = Identifier.open(fused.store, **common)
    every = Identifier.open(fused.store, companion=identifier.companion, companion_plan=CompanionPlan(), **common)
    two = Identifier.open(fused.store, companion=identifier.companion, companion_plan=CompanionPlan(shortlist=2),
                          **common)
    signature, companion = _query_signatures(fused, fused.queries[0])
    neighbours = spatial_neighbours(signature.keypoints, identifier.gv_alpha)
    with fused.store.sessionmaker() as session:
        ids = np.array(sorted(set(session.scalars(select(SignatureRecord.image_id)))), np.int64)

    def scores(by, described):
        return {p.enrolled.image_id: p.score for p in by._verify(signature, described, neighbours, ids,
                                                                  {int(i): 0.0 for i in ids})}

    alone, full, short = scores(sift, None), scores(every, companion), scores(two, companion)
    best = sorted(alone, key=lambda i: (-alone[i], list(ids).index(i)))[:2]
    assert all(short[i] == full[i] > alone[i] for i in best)
    assert all(short[i] == alone[i] for i in alone if i not in best)


def test_the_served_companion_plan_names_the_tree_and_its_calibration_records_the_limits(fused):
    identifier = fused.identifier
    limited = Identifier.open(fused.store, backend=identifier.backend, companion=identifier.companion)
    assert limited.companion_plan == COMPANION_PLAN
    for item in fused.queries:
        result = limited.identify(item.path.read_bytes(), top_k=2, log=False)
        assert result.best is not None and result.best.tree_ref == item.tree_ref, result.to_dict(False)
    plan = COMPANION_PLAN
    assert limited.status()["companion"] == {"keypoints": plan.keypoints, "shortlist": plan.shortlist,
                                             "thread": plan.thread}
    paths = [item.path for item in fused.queries[:4]]
    calibration = calibrate(limited, paths[:2], paths[2:], store=False, progress=False)
    assert calibration.companion == plan.record() == {"keypoints": plan.keypoints, "shortlist": plan.shortlist}
    assert calibrate(identifier, paths[:2], paths[2:], store=False, progress=False).companion is None
