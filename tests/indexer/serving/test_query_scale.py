"""The second look at other scales (`indexer.serving.query_scale`): real SQLite, real FAISS, SIFT
signatures of field photos (`indexer.synth.field`) — bark enrolled square-on, queried from 2× away."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from indexer.core.imageio import decode_image
from indexer.core.keypoints import working_factor
from indexer.core.matching import lowe_ratio, spatial_neighbours
from indexer.core.signatures import SIGNATURE_PRESETS, compute_signature, make_backend
from indexer.core.vocabulary import train_vocabulary
from indexer.serving.catalogue_edits import get_or_create_surface, get_or_create_tree
from indexer.serving.identifier import Identifier
from indexer.serving.query_photos import QueryPhoto, QuerySignature
from indexer.serving.query_scale import (
    SECOND_LOOK_MIN_SCORE,
    parse_factors,
    parse_tilts,
    rescaled_image,
    rescaled_query,
    second_look,
    views,
)
from indexer.serving.results import StageTimer
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.database import Store
from indexer.synth.cropped import Shot
from indexer.synth.field import FieldShot, render_field_surface

SURFACES = 3


@pytest.fixture(scope="module")
def field(tmp_path_factory):
    """An identifier with SURFACES surfaces enrolled square-on (two photos each), and per surface
    a side-lit query from 2× away; a fourth surface's far photo never enrolled."""
    root = tmp_path_factory.mktemp("query-scale")
    store = Store(f"sqlite:///{root / 'barkid.sqlite'}", root)
    backend, conf = make_backend("sift"), SIGNATURE_PRESETS["sift"]
    enrolled, far = {}, {}
    for index in range(SURFACES + 1):
        shots = [FieldShot(Shot("standard", "front", pose)) for pose in (0, 1)]
        _, photos = render_field_surface(7, index, shots + [FieldShot(Shot("standard", "left", 2), distance=2.0)])
        enrolled[index], far[index] = photos[:2], photos[2]
    descriptors = [compute_signature(decode_image(p), None, backend, conf).descriptors
                   for index in range(SURFACES) for p in enrolled[index]]
    save_vocabulary(store, train_vocabulary(descriptors, k=64, seed=0, descriptor_model=backend.model_id),
                    signature_conf=conf)
    identifier = Identifier.open(store, backend=backend)
    with store.session() as session:
        surfaces = {i: get_or_create_surface(session, get_or_create_tree(session, f"T{i}"), f"T{i}_frame-1").id
                    for i in range(SURFACES)}
    with identifier.batch():
        for index in range(SURFACES):
            for number, photo in enumerate(enrolled[index]):
                identifier.enroll_image(surfaces[index], photo, f"T{index}_{number}.jpg")
    yield identifier, far
    store.dispose()


def test_factors_are_parsed_bounded_and_off_means_none():
    assert parse_factors("off") == () and parse_factors("") == () and parse_factors(None) == ()
    assert parse_factors("0.5,2") == (0.5, 2.0) and parse_factors([2]) == (2.0,)
    for bad in ("1", "3", "0.1", "two"):
        with pytest.raises(ValueError):
            parse_factors(bad)


@pytest.mark.parametrize(("size", "factor"), [((758, 225), 2.0), ((758, 225), 0.5), ((4000, 3000), 2.0),
                                              ((4000, 3000), 0.5)])
def test_the_rescaled_photo_is_detected_at_the_factor_times_the_first_pass_scale(size, factor):
    conf = replace(SIGNATURE_PRESETS["sift"], max_side=1280)  # the query working size
    image = np.zeros((size[1], size[0], 3), np.uint8)
    resized, plain = rescaled_image(image, conf, factor)
    first = size[0] / working_factor(*size, conf.phi, conf.max_side)  # detection width, first pass
    second = resized.shape[1] / working_factor(resized.shape[1], resized.shape[0], plain.phi, plain.max_side)
    assert plain.max_side is None and second / first == pytest.approx(factor, rel=0.01)


def test_rescaled_keypoints_lie_in_the_photo_frame_and_keep_the_first_pass_measures(field):
    identifier, far = field
    photo = QueryPhoto(far[0])
    image = decode_image(far[0])
    conf = identifier.query_conf
    signature, companion = identifier.maker.signatures(image, None, conf=conf)
    first = QuerySignature(signature, companion, np.zeros((0, 1)), (image.shape[1], image.shape[0]))
    again = rescaled_query(identifier.maker, photo, image, conf, (0.5, 2.0), identifier.gv_alpha, first)
    kp = again.signature.keypoints
    assert len(signature) < len(kp) <= 2 * conf.max_keypoints and again.size == first.size
    assert kp[:, 0].min() >= -1 and kp[:, 0].max() <= image.shape[1] and kp[:, 1].max() <= image.shape[0]
    assert again.signature.bow is not None and again.signature.descriptors.shape == (len(kp), 128)


@pytest.mark.parametrize(("rescale", "tilts"), [((0.5, 2.0), ()), ((), (1.56,)), ((2.0,), (1.22,))])
def test_only_a_novel_answer_takes_the_one_extra_pass(field, rescale, tilts):
    identifier, far = field
    try:
        identifier.query_rescale, identifier.query_tilts = (), ()
        plain = [identifier.identify(far[i], log=False) for i in range(SURFACES + 1)]
        identifier.query_rescale, identifier.query_tilts = rescale, tilts
        second = [identifier.identify(far[i], log=False) for i in range(SURFACES + 1)]
    finally:
        identifier.query_rescale, identifier.query_tilts = (), ()
    assert all("rescale" not in r.timings_ms for r in plain)
    for before, after in zip(plain, second):
        assert ("rescale" in after.timings_ms) == before.novel  # a named tree is answered as before
        if not before.novel:
            assert after.candidates[0].tree_id == before.candidates[0].tree_id
    assert second[SURFACES].novel  # the never-enrolled far photo stays novel after the second look


def test_tilts_are_parsed_bounded_and_each_makes_two_area_keeping_views():
    assert parse_tilts("off") == () and parse_tilts(None) == ()
    assert parse_tilts("1.22,1.56") == (1.22, 1.56)
    for bad in ("1", "0.8", "2.5", "steep"):
        with pytest.raises(ValueError):
            parse_tilts(bad)
    found = views((0.5,), (1.44,))
    assert found[0] == (0.5, 0.5)
    assert found[1] == pytest.approx((1.2, 1 / 1.2)) and found[2] == pytest.approx((1 / 1.2, 1.2))
    assert all(fx * fy == pytest.approx(1.0) for fx, fy in found[1:])


def test_a_tilted_view_of_a_turned_photo_matches_the_square_on_photo_better_than_the_photo_itself():
    shots = [FieldShot(Shot("standard", "front", 0)), FieldShot(Shot("standard", "front", 1), yaw_deg=50.0)]
    _, (square_on, turned) = render_field_surface(7, 0, shots)
    backend, conf = make_backend("sift"), replace(SIGNATURE_PRESETS["sift"], max_side=1280)
    enrolled = compute_signature(decode_image(square_on), None, backend, conf)
    image = decode_image(turned)

    def matches(signature) -> int:
        return len(lowe_ratio(signature.descriptors, enrolled.descriptors, 0.8).pairs)

    plain = compute_signature(image, None, backend, conf)
    resized, plain_conf = rescaled_image(image, conf, views((), (1.56,))[0])  # stretched along the width
    assert resized.shape[1] > image.shape[1] and resized.shape[0] < image.shape[0]
    tilted = compute_signature(resized, None, backend, plain_conf)
    assert matches(tilted) > 1.2 * matches(plain), (matches(tilted), matches(plain))


def test_a_second_look_names_a_tree_only_at_a_score_of_at_least_the_uncalibrated_default(field):
    identifier, far = field
    photo, image = QueryPhoto(far[SURFACES]), decode_image(far[SURFACES])  # the never-enrolled far photo
    conf = identifier.query_conf
    signature, companion = identifier.maker.signatures(image, None, conf=conf)
    first = QuerySignature(signature, companion, spatial_neighbours(signature.keypoints, identifier.gv_alpha),
                           (image.shape[1], image.shape[0]))
    again = rescaled_query(identifier.maker, photo, image, conf, views((0.5, 2.0), (1.56,)), identifier.gv_alpha,
                           first)
    try:
        identifier.threshold_override = 1000.0
        s1 = identifier.search_signatures([first], StageTimer()).candidates[0].score
        s2 = identifier.search_signatures([again], StageTimer()).candidates[0].score
        assert s1 < s2 < SECOND_LOOK_MIN_SCORE  # more keypoints, a higher chance score, still a stranger
        identifier.threshold_override = (s1 + s2) / 2  # what a calibration below the floor could serve
        identifier.query_rescale, identifier.query_tilts = (0.5, 2.0), (1.56,)
        novel_first = identifier.search_signatures([first], StageTimer())
        answer = second_look(identifier, [photo], [image], [first], novel_first, StageTimer())
        second = identifier.search_signatures([again], StageTimer())
    finally:
        identifier.threshold_override = None
        identifier.query_rescale, identifier.query_tilts = (), ()
    assert novel_first.novel and not second.novel  # the served threshold alone would let the second look name it
    assert answer.novel and "rescale" in answer.timings_ms
