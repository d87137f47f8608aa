"""The vote index: LNBNN votes, flat and IVF-PQ kinds, durable files, catch-up with the database.

Descriptors are SIFT's of real rendered bark (`indexer.synth.cropped`), not random vectors: votes
must find a photo of the same surface under another light among other bark surfaces.
"""

from __future__ import annotations

import json

import faiss
import numpy as np
import pytest

from indexer.core.imageio import decode_image
from indexer.core.signatures import compute_signature, make_backend, preset, root_sift
from indexer.store.blobs import encode_bow, encode_descriptors, encode_keypoints
from indexer.store.database import Store
from indexer.store.schema import ImageRecord, SignatureRecord, Surface, Tree
from indexer.store.vote_index import (
    BITMAP_MAX_BYTES,
    KEYPOINT_BITS,
    NOT_BATCH_MAX,
    TRAIN_PER_LIST,
    TRAIN_VECTORS_MAX,
    VoteIndex,
    VoteIndexCorrupt,
    catch_up,
    lnbnn_votes,
    rebuild_from_database,
    vote_ids,
    vote_space,
)
from indexer.synth.cropped import Shot, render_cropped_surface

SURFACES = 8


@pytest.fixture(scope="module")
def bark() -> dict[str, dict[int, np.ndarray]]:
    """SIFT descriptors (n, 128) of 8 rendered surfaces: 'front' (standard, front lamp) and
    'side' (standard, left lamp, another pose)."""
    backend = make_backend("sift")
    conf = preset("sift")
    out: dict[str, dict[int, np.ndarray]] = {"front": {}, "side": {}}
    for index in range(SURFACES):
        _, photos = render_cropped_surface(5, index, [Shot("standard", "front", 0), Shot("standard", "left", 1)])
        for name, data in zip(("front", "side"), photos):
            image = decode_image(data, max_side=conf.max_side)
            out[name][index + 1] = compute_signature(image, None, backend, conf).descriptors.astype(np.float32)
    return out


def test_lnbnn_votes_count_a_photo_once_per_query_descriptor_by_its_nearest_descriptor():
    photo = 7
    labels = np.array([[vote_ids(photo, 3)[0], vote_ids(photo, 3)[1], vote_ids(9, 1)[0]]])
    distances = np.array([[1.0, 4.0, 16.0]])  # sqrt: 1, 2, 4 → background 4 (K + 1 = 3)
    ids, votes = lnbnn_votes(distances, labels, neighbours=2)
    assert ids.tolist() == [photo]
    assert votes.tolist() == [pytest.approx(3.0)]  # 4 − 1, not 4 − 1 + 4 − 2


def test_lnbnn_votes_skip_rows_without_a_background_neighbour():
    labels = np.array([[vote_ids(3, 1)[0], -1]])
    ids, votes = lnbnn_votes(np.array([[1.0, np.inf]]), labels, neighbours=1)
    assert len(ids) == 0 and len(votes) == 0


def test_votes_find_the_surface_under_another_light_first(bark):
    index = VoteIndex(128)
    for image_id, descriptors in bark["front"].items():
        index.add(image_id, descriptors)
    assert index.kind == "flat"
    right = sum(index.search(bark["side"][i], 3).ids[0] == i for i in bark["side"])
    assert right >= SURFACES - 1


def test_ivfpq_kind_keeps_the_ranking(bark):
    index = VoteIndex(128, flat_max=10, pq_m=16)
    training = np.concatenate(list(bark["front"].values()))
    index.reset(16, training)
    for image_id, descriptors in bark["front"].items():
        index.add(image_id, descriptors)
    assert index.kind == "ivfpq" and index.ntotal == len(training)
    right = sum(index.search(bark["side"][i], 3).ids[0] == i for i in bark["side"])
    assert right >= SURFACES - 2


def test_remove_and_replace_drop_every_descriptor_of_a_photo(bark):
    index = VoteIndex(128)
    index.add(1, bark["front"][1])
    index.add(2, bark["front"][2])
    assert index.remove([1]) == len(bark["front"][1])
    assert index.image_ids() == {2}
    index.add(2, bark["front"][3])
    assert index.ntotal == len(bark["front"][3])
    assert 1 not in index.search(bark["side"][1], 5).ids


def test_search_keeps_only_admissible_photos(bark):
    index = VoteIndex(128)
    for image_id, descriptors in bark["front"].items():
        index.add(image_id, descriptors)
    found = index.search(bark["side"][1], 10, allowed_ids=np.array([2, 3]))
    assert set(found.ids.tolist()) <= {2, 3}


def test_add_refuses_more_descriptors_than_an_id_can_hold():
    with pytest.raises(ValueError, match="at most"):
        VoteIndex(4).add(1, np.zeros((1 << KEYPOINT_BITS, 4), np.float32))


def test_saved_index_loads_identically_and_a_damaged_file_is_refused(bark, tmp_path):
    index = VoteIndex(128, tmp_path / "votes.faiss")
    for image_id, descriptors in bark["front"].items():
        index.add(image_id, descriptors)
    index.generation = 12
    path = index.save()
    loaded = VoteIndex.load(path)
    assert loaded.generation == 12 and loaded.image_ids() == index.image_ids()
    assert loaded.search(bark["side"][4], 5).ids.tolist() == index.search(bark["side"][4], 5).ids.tolist()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(VoteIndexCorrupt, match="checksum"):
        VoteIndex.load(path)
    with pytest.raises(FileNotFoundError):
        VoteIndex.load(tmp_path / "absent.faiss")


def test_rootsift_space_votes_as_an_index_of_the_mapped_rows_and_keeps_the_stored_rows_unchanged(bark):
    mapped, reference = VoteIndex(128, space="rootsift"), VoteIndex(128)
    for image_id, descriptors in bark["front"].items():
        kept = descriptors.copy()
        mapped.add(image_id, descriptors)
        reference.add(image_id, root_sift(descriptors))
        assert np.array_equal(descriptors, kept)
    for i in bark["side"]:
        got, want = mapped.search(bark["side"][i], 5), reference.search(root_sift(bark["side"][i]), 5)
        assert got.ids.tolist() == want.ids.tolist()
        assert np.allclose(got.votes, want.votes)
    assert sum(mapped.search(bark["side"][i], 3).ids[0] == i for i in bark["side"]) >= SURFACES - 1


def test_the_vote_space_survives_a_save_and_a_file_from_before_spaces_holds_the_rows_as_stored(bark, tmp_path):
    index = VoteIndex(128, tmp_path / "votes.faiss", space="rootsift")
    index.add(1, bark["front"][1])
    path = index.save()
    assert VoteIndex.load(path).space == "rootsift"
    sidecar = path.with_name(path.name + ".json")
    meta = json.loads(sidecar.read_text())
    del meta["space"]
    sidecar.write_text(json.dumps(meta))
    assert VoteIndex.load(path).space == "raw"
    with pytest.raises(ValueError, match="space"):
        VoteIndex(128, space="hellinger")


def test_only_sifts_own_rows_are_mapped_to_rootsift():
    assert vote_space("sift:opencv-4.12.0") == "rootsift"
    assert vote_space("sift:opencv-4.12.0", mapped=False) == "raw"
    assert vote_space("rootsift:opencv-4.12.0") == "raw"  # already RootSIFT
    assert vote_space("deepbark-int8:7176c71359a6") == "raw"


def _enroll(store: Store, image_id: int, descriptors: np.ndarray, model: str = "sift:test") -> None:
    with store.session() as session:
        if session.get(Tree, 1) is None:
            session.add(Tree(id=1, external_ref="t"))
            session.flush()
            session.add(Surface(id=1, tree_id=1, label="t_frame-1"))
            session.flush()
        session.add(ImageRecord(id=image_id, surface_id=1, path=f"{image_id}.jpg", sha256=f"{image_id:064d}",
                                width=10, height=10, bytes=1))
        rows, cols, dtype, blob = encode_descriptors(descriptors)
        session.add(SignatureRecord(image_id=image_id, descriptor_model=model, n=len(descriptors),
                                    keypoints=encode_keypoints(np.zeros((len(descriptors), 4), np.float32)),
                                    descriptor_rows=rows, descriptor_cols=cols, descriptor_dtype=dtype,
                                    descriptors=blob, bow=encode_bow(np.ones(4, np.float32))))
        store.bump_index_generation(session)


def test_catch_up_reads_only_the_photos_added_and_drops_those_deleted(bark, tmp_path):
    store = Store(None, tmp_path / "data")
    for image_id in (1, 2, 3):
        _enroll(store, image_id, bark["front"][image_id])
    index = rebuild_from_database(VoteIndex(128), store, "sift:test")
    assert index.image_ids() == {1, 2, 3} and index.generation == store.index_generation()
    _enroll(store, 4, bark["front"][4])
    with store.session() as session:
        session.delete(session.get(ImageRecord, 2))
        store.bump_index_generation(session)
    assert catch_up(index, store, "sift:test") == (1, 1)
    assert index.image_ids() == {1, 3, 4} and index.generation == store.index_generation()
    assert index.search(bark["side"][4], 1).ids.tolist() == [4]
    assert catch_up(index, store, "sift:test") == (0, 0)
    store.dispose()


def test_held_names_only_the_asked_photos_the_index_holds(bark):
    index = VoteIndex(128)
    for image_id in (1, 2, 3):
        index.add(image_id, bark["front"][image_id])
    assert index.held([2, 3, 9]) == {2, 3} and index.held([]) == set()


def test_an_index_whose_lists_its_training_sample_caps_is_not_rebuilt_at_every_catch_up(bark, tmp_path):
    """Where 4·√n asks for four times the lists the most a rebuild trains on can train (past
    134M descriptors, about 3·10⁵ photos, with TRAIN_VECTORS_MAX), a rebuild trains the same
    capped lists again, so the index must count as fitting. Here the cap is 1,950 / 39 = 50
    lists, and 4·√n asks for 256."""
    store = Store(None, tmp_path / "data")
    photos = {i: bark[light][s] for i, (light, s) in enumerate(
        ((light, s) for light in ("front", "side") for s in bark[light]), start=1)}
    for image_id in list(photos)[:-1]:
        _enroll(store, image_id, photos[image_id])
    index = rebuild_from_database(VoteIndex(128, flat_max=1000, pq_m=8, train_vectors=1950, train_vectors_max=1950),
                                  store, "sift:test")
    assert index.kind == "ivfpq" and index.nlist <= 50
    assert int(2 ** round(np.log2(4 * np.sqrt(index.ntotal)))) >= 4 * index.nlist  # what 4·√n alone asks for
    assert not index.needs_rebuild()
    faiss_index = index._index
    last = max(photos)
    _enroll(store, last, photos[last])
    assert catch_up(index, store, "sift:test") == (1, 0)
    assert index._index is faiss_index and not index.needs_rebuild()  # added to, not rebuilt
    assert index.search(photos[last], 1).ids.tolist() == [last]
    store.dispose()


def test_an_index_with_too_few_lists_for_its_size_still_asks_for_a_rebuild(bark):
    index = VoteIndex(128, flat_max=1000, pq_m=8, train_vectors=1950, train_vectors_max=1950)
    training = np.concatenate(list(bark["front"].values()))
    index.reset(4, training)
    for image_id, descriptors in bark["front"].items():
        index.add(image_id, descriptors)
    assert index.nlist_for(index.ntotal) >= 4 * 4 and index.needs_rebuild()


def test_a_rebuild_trains_39_descriptors_for_each_list_four_root_n_asks_for_up_to_its_most():
    """4·√n lists from a sample that can train them: 10⁴ photos (4.1M descriptors) 8,192 lists,
    10⁵ (41M) 32,768 — not the 5,128 that 200,000 training descriptors capped every size at."""
    index = VoteIndex(128)
    assert (index.nlist_for(4_138_116), index.train_vectors_for(4_138_116)) == (8192, 8192 * TRAIN_PER_LIST)
    assert (index.nlist_for(41_381_160), index.train_vectors_for(41_381_160)) == (32_768, TRAIN_VECTORS_MAX)
    assert index.nlist_for(200_000_000) == TRAIN_VECTORS_MAX // TRAIN_PER_LIST  # 4·√n: 65,536, capped
    assert (index.nlist_for(150_000), index.train_vectors_for(150_000)) == (2048, 150_000)  # at least 200,000, ≤ n
    assert index.nlist_for(99_999) == 0


def test_an_index_of_many_lists_routes_by_an_hnsw_graph_and_keeps_it_through_a_save(bark, tmp_path):
    index = VoteIndex(128, tmp_path / "votes.faiss", flat_max=10, pq_m=16, hnsw_lists=32)
    training = np.concatenate(list(bark["front"].values()))
    index.reset(32, training)
    for image_id, descriptors in bark["front"].items():
        index.add(image_id, descriptors)
    assert (index.kind, index.quantizer, index.nlist) == ("ivfpq", "hnsw", 32)
    right = sum(index.search(bark["side"][i], 3).ids[0] == i for i in bark["side"])
    assert right >= SURFACES - 2
    path = index.save()
    loaded = VoteIndex.load(path)
    assert loaded.quantizer == "hnsw" and json.loads(path.with_name(path.name + ".json").read_text())["quantizer"] == "hnsw"
    assert loaded.search(bark["side"][3], 5).ids.tolist() == index.search(bark["side"][3], 5).ids.tolist()
    sidecar = path.with_name(path.name + ".json")
    sidecar.write_text(json.dumps(json.loads(sidecar.read_text()) | {"quantizer": "flat"}))
    with pytest.raises(VoteIndexCorrupt, match="quantizer"):
        VoteIndex.load(path)


def test_only_the_strongest_query_descriptors_vote_when_capped(bark):
    """Keypoints are stored strongest first: a cap of N votes with the query's first N rows."""
    capped, full = VoteIndex(128, query_descriptors=60), VoteIndex(128)
    for image_id, descriptors in bark["front"].items():
        capped.add(image_id, descriptors)
        full.add(image_id, descriptors)
    query = bark["side"][2]
    got, want = capped.search(query, 5), full.search(query[:60], 5)
    assert len(query) > 60 and got.ids.tolist() == want.ids.tolist()
    np.testing.assert_allclose(got.votes, want.votes)
    assert all(pairs[:, 0].max() < 60 for pairs in got.pairs.values())


def _trees(bark, index: VoteIndex, left_out: int | None = None) -> np.ndarray:
    """Fill `index` with both photos of every surface (tree t: photos t and 100 + t) but those of
    tree `left_out`; returns the image ids added (m,)."""
    added = []
    for tree in bark["front"]:
        if tree == left_out:
            continue
        for image_id, descriptors in ((tree, bark["front"][tree]), (100 + tree, bark["side"][tree])):
            index.add(image_id, descriptors)
            added.append(image_id)
    return np.array(added, np.int64)


def _same_votes(found, reference, rtol: float = 0.0) -> None:
    assert found.ids.tolist() == reference.ids.tolist()
    np.testing.assert_allclose(found.votes, reference.votes, rtol=rtol)
    assert found.pairs.keys() == reference.pairs.keys()
    for image_id, pairs in reference.pairs.items():
        np.testing.assert_array_equal(found.pairs[image_id], pairs)


@pytest.mark.parametrize("kind", ["flat", "ivfpq"])
def test_a_tree_left_out_votes_as_a_gallery_that_never_held_it(bark, kind):
    """Leaving the query's own tree out inside the search: every one of the K + 1 neighbours is an
    admissible photo's, and the votes are those of a gallery without the tree (IVF-PQ too: the same
    trained lists and codes, so equal up to float rounding)."""
    indexes = [VoteIndex(128, flat_max=10, pq_m=16) for _ in range(2)]
    if kind == "ivfpq":
        training = np.concatenate(list(bark["front"].values()) + list(bark["side"].values()))
        for index in indexes:
            index.reset(16, training)
    full, without = indexes
    _trees(bark, full)
    for tree in (2, 5):
        without.reset(without.nlist, training if kind == "ivfpq" else None)
        admissible = _trees(bark, without, left_out=tree)
        query = bark["side"][tree][:200]
        selector = full.selector(admissible)
        params = full._parameters(selector)
        _, labels = full._index.search(np.ascontiguousarray(query), full.neighbours + 1, params=params)
        assert (labels >= 0).all() and np.isin(labels >> KEYPOINT_BITS, admissible).all()
        _same_votes(full.search(query, 200, admissible), without.search(query, 200), rtol=1e-6)


def test_the_search_without_anything_left_out_is_the_unfiltered_one(bark):
    index = VoteIndex(128)
    held = _trees(bark, index)
    assert index.selector(held) is None
    _same_votes(index.search(bark["side"][3], 200, held), index.search(bark["side"][3], 200))
    assert len(index.search(bark["side"][3], 200, np.array([999])).ids) == 0


def test_few_admissible_photos_fill_every_neighbour_place(bark):
    """A geo-like filter admitting two photos of sixteen: all K neighbour places of every query
    descriptor are theirs."""
    index = VoteIndex(128)
    _trees(bark, index)
    admissible = np.array([4, 104])
    found = index.search(bark["side"][4], 200, admissible)
    assert set(found.ids.tolist()) == {4, 104}
    rows = len(bark["side"][4])
    assert sum(len(p) for p in found.pairs.values()) == rows * index.neighbours  # every place theirs


def test_many_photos_left_out_are_selected_by_a_bitmap_or_past_its_size_by_a_batch(bark):
    """More than NOT_BATCH_MAX descriptors left out (24 copies of 8 photos, two admitted): a
    bitmap over descriptor ids; with photo ids whose bitmap would pass BITMAP_MAX_BYTES, a batch
    of the admitted ids. Both give the votes of an index of the admitted photos alone."""
    far = (BITMAP_MAX_BYTES // 512) + 10
    small, large, alone = VoteIndex(128), VoteIndex(128), VoteIndex(128)
    for copy in range(24):
        for tree in bark["front"]:
            small.add(100 * copy + tree, bark["front"][tree])
            large.add(far + 100 * copy + tree, bark["front"][tree])
    admitted = np.array([3, 4])
    for tree in admitted.tolist():
        alone.add(tree, bark["front"][tree])
    assert small.ntotal - len(bark["front"][3]) - len(bark["front"][4]) > NOT_BATCH_MAX
    assert isinstance(small.selector(admitted), faiss.IDSelectorBitmap)
    assert isinstance(large.selector(far + admitted), faiss.IDSelectorBatch)
    reference = alone.search(bark["side"][3], 200)
    _same_votes(small.search(bark["side"][3], 200, admitted), reference)
    found = large.search(bark["side"][3], 200, far + admitted)
    assert (found.ids - far).tolist() == reference.ids.tolist()
    np.testing.assert_array_equal(found.votes, reference.votes)
