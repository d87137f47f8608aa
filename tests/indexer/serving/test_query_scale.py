"""The second look at other scales (`indexer.serving.query_scale`): real SQLite, real FAISS, SIFT
signatures of field photos (`indexer.synth.field`) — bark enrolled square-on, queried from 2× away."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from indexer.core.imageio import decode_image
from indexer.core.keypoints import working_factor
from indexer.core.signatures import SIGNATURE_PRESETS, compute_signature, make_backend
from indexer.core.vocabulary import train_vocabulary
from indexer.serving.catalogue_edits import get_or_create_surface, get_or_create_tree
from indexer.serving.identifier import Identifier
from indexer.serving.query_photos import QueryPhoto, QuerySignature
from indexer.serving.query_scale import parse_factors, rescaled_image, rescaled_query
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


def test_only_a_novel_answer_takes_the_one_extra_pass(field):
    identifier, far = field
    try:
        identifier.query_rescale = ()
        plain = [identifier.identify(far[i], log=False) for i in range(SURFACES + 1)]
        identifier.query_rescale = (0.5, 2.0)
        second = [identifier.identify(far[i], log=False) for i in range(SURFACES + 1)]
    finally:
        identifier.query_rescale = ()
    assert all("rescale" not in r.timings_ms for r in plain)
    for before, after in zip(plain, second):
        assert ("rescale" in after.timings_ms) == before.novel  # a named tree is answered as before
        if not before.novel:
            assert after.candidates[0].tree_id == before.candidates[0].tree_id
    assert second[SURFACES].novel  # the never-enrolled far photo stays novel after the second look
