"""A large photo decoded reduced (`decode_image(..., max_side=)`) gives the signature and the search
result of its full decode: keypoints in the full photo's pixels, retrieval unchanged. Real SIFT,
real SQLite file, real FAISS, the `synth_small` crops."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from indexer.core.imageio import ReducedImage, decode_image, encode_jpeg, photo_size, read_image, read_mask
from indexer.core.keypoints import working_factor
from indexer.core.signatures import compute_signature, make_backend, preset
from indexer.core.vocabulary import train_vocabulary
from indexer.pipeline.demo import demo_signature_conf
from indexer.pipeline.photos import crop_synth_dataset, discover_photos
from indexer.serving.catalogue_edits import get_or_create_surface, get_or_create_tree
from indexer.serving.identifier import Identifier
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.database import Store
from indexer.store.schema import ImageRecord

ENROLLED_POSES = ("front_0", "front_1", "left_0", "right_0")
QUERY_POSE = "left_3"


def texture(width: int, height: int, seed: int = 0) -> np.ndarray:
    """(height, width, 3) u8 band-pass noise: corners at several scales for SIFT."""
    rng = np.random.default_rng(seed)
    grey = np.zeros((height, width), np.float32)
    for cell, weight in ((8, 0.5), (32, 1.0), (128, 0.8)):
        coarse = rng.standard_normal((height // cell + 2, width // cell + 2)).astype(np.float32)
        grey += weight * cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    pixels = np.clip(128 + 40 * grey / grey.std(), 0, 255).astype(np.uint8)
    return cv2.cvtColor(pixels, cv2.COLOR_GRAY2BGR)


def nearest(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each row of a (N, 2), the distance to and index of its nearest row of b (M, 2)."""
    distances = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    index = distances.argmin(axis=1)
    return distances[np.arange(len(a)), index], index


def test_keypoints_of_a_reduced_decode_are_those_of_the_full_decode_in_the_photos_pixels():
    conf = preset("sift")  # working size 1600 px
    data = encode_jpeg(texture(3600, 2700), quality=92)
    full_image = decode_image(data)
    reduced_image = decode_image(data, max_side=conf.max_side)
    assert isinstance(reduced_image, ReducedImage) and reduced_image.shape == (1350, 1800, 3)
    backend = make_backend("sift")
    full = compute_signature(full_image, None, backend, conf)
    reduced = compute_signature(reduced_image, None, backend, conf)
    assert len(full) == len(reduced) == conf.max_keypoints
    scale = working_factor(3600, 2700, conf.phi, conf.max_side)  # photo px per working px: 2.25
    distance, index = nearest(reduced.keypoints[:, :2], full.keypoints[:, :2])
    at_working_scale = distance / scale
    assert np.mean(at_working_scale <= 2.0) >= 0.95, np.percentile(at_working_scale, [50, 90, 99])
    assert np.median(at_working_scale) < 0.5
    close = at_working_scale <= 2.0
    sizes = reduced.keypoints[close, 2] / full.keypoints[index[close], 2]
    assert np.median(np.abs(sizes - 1)) < 0.05  # sizes in the photo's pixels as well
    assert reduced.keypoints[:, 0].max() > 1800 and reduced.keypoints[:, 1].max() > 1350  # not the reduced frame
    assert (reduced.keypoints[:, 0] < 3600).all() and (reduced.keypoints[:, 1] < 2700).all()


def test_a_mask_of_the_full_photo_applies_to_its_reduced_decode():
    conf = preset("sift")
    data = encode_jpeg(texture(3600, 2700, seed=1), quality=92)
    mask = np.zeros((2700, 3600), np.uint8)
    mask[:, :1800] = 255  # bark on the left half only
    backend = make_backend("sift")
    full = compute_signature(decode_image(data), mask, backend, conf)
    reduced = compute_signature(decode_image(data, max_side=conf.max_side), mask, backend, conf)
    assert len(reduced) > 100 and abs(len(reduced) - len(full)) <= 0.05 * len(full)
    assert reduced.keypoints[:, 0].max() < 1800


@pytest.fixture(scope="module")
def small_forest(synth_small, tmp_path_factory):
    """Two trees' surfaces enrolled (4 photos each) under the demo's signature settings (working
    size 1600 px); returns (identifier, held-out query items)."""
    root = tmp_path_factory.mktemp("reduced")
    crops = crop_synth_dataset(synth_small, root / "crops", progress=False)
    items = [i for i in discover_photos(crops, progress=False) if i.tree_ref in ("EL-tree-1", "RP-tree-1")]
    enrolled = [i for i in items if i.path.stem.split("_", 2)[-1] in ENROLLED_POSES]
    queries = [i for i in items if i.path.stem.split("_", 2)[-1] == QUERY_POSE]
    store = Store(f"sqlite:///{root / 'data' / 'barkid.sqlite'}", root / "data")
    backend, conf = make_backend("sift"), demo_signature_conf("sift")
    assert conf.max_side == 1600
    loaded = [(i, read_image(i.path), read_mask(i.mask_path)) for i in enrolled]
    vocabulary = train_vocabulary([compute_signature(image, mask, backend, conf).descriptors
                                   for _, image, mask in loaded], k=64, seed=0, descriptor_model=backend.model_id)
    save_vocabulary(store, vocabulary, signature_conf=conf)
    identifier = Identifier.open(store, backend=backend)
    with store.session() as session:
        surfaces = {i.surface_label: get_or_create_surface(session, get_or_create_tree(session, i.tree_ref),
                                                           i.surface_label).id for i in enrolled}
    with identifier.batch():
        for item, image, mask in loaded:
            identifier.enroll_image(surfaces[item.surface_label], item.path.read_bytes(), item.path.name,
                                    image=image, mask=mask)
    yield identifier, queries
    store.dispose()


def test_a_large_query_decoded_reduced_finds_what_its_full_decode_finds(small_forest):
    identifier, queries = small_forest
    assert len(queries) == 4
    for item in queries:
        crop = read_image(item.path)
        large = cv2.resize(crop, (crop.shape[1] * 4, crop.shape[0] * 4), interpolation=cv2.INTER_CUBIC)
        data = encode_jpeg(large, quality=92)
        full = identifier.identify(data, image=decode_image(data), log=False, top_k=2)
        reduced = identifier.identify(data, log=False, top_k=2)  # decoded reduced inside
        assert reduced.query_size == full.query_size == (large.shape[1], large.shape[0])
        # The same best photo; the runner-up can swap with another photo of similar score, since
        # CLAHE's tiles see the two decodes' small pixel differences.
        assert reduced.candidates[0].image_id == full.candidates[0].image_id
        assert reduced.best.tree_ref == full.best.tree_ref == item.tree_ref
        assert not reduced.novel
        assert abs(reduced.best.score - full.best.score) <= 0.2 * full.best.score
        assert np.all(reduced.best.matches[:, 0] < large.shape[1])  # drawn on the photo that was sent


def test_a_large_photo_enrolled_reduced_records_its_full_size(small_forest):
    identifier, queries = small_forest
    crop = read_image(queries[0].path)
    large = cv2.resize(crop, (crop.shape[1] * 4, crop.shape[0] * 4), interpolation=cv2.INTER_CUBIC)
    with identifier.store.session() as session:
        surface_id = get_or_create_surface(session, get_or_create_tree(session, "BIG-tree-1"), "BIG-tree-1_frame-1").id
    image_id = identifier.enroll_image(surface_id, encode_jpeg(large, quality=90), "large.jpg")
    try:
        with identifier.store.sessionmaker() as session:
            record = session.get(ImageRecord, image_id)
            assert (record.width, record.height) == (large.shape[1], large.shape[0]) == photo_size(large)
    finally:
        identifier.delete_images([image_id])
