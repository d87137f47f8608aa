"""The vote pre-filter under a geographic filter: far photos take no neighbour place.

A real SQLite store of SIFT descriptors of rendered bark, trees near and far, the admissible
photos from `geo.admissible_image_ids`, and the vote index built from the database.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from indexer.serving.defaults import SURFACE_PHOTOS
from indexer.serving.geo import admissible_image_ids
from indexer.serving.prefilter import VotePrefilter, prefilter_space, votes_file
from indexer.serving.thresholds import calibration_applies
from indexer.store.database import Store
from indexer.store.vote_index import VoteIndex
from tests.support.vote_gallery import MODEL, VOCABULARY, enroll, render_bark, save_older_lists

NEAR, FAR = (46.80, 7.15), (47.20, 8.10)  # about 85 km apart


@pytest.fixture(scope="module")
def bark() -> dict[str, list[np.ndarray]]:
    return render_bark()


def _near_trees(store: Store, bark) -> None:
    """Trees 1–3 near (photo t: surface t − 1 front-lit); tree 4 without a location."""
    for tree in (1, 2, 3):
        enroll(store, tree, NEAR, {tree: bark["front"][tree - 1]})
    enroll(store, 4, None, {4: bark["front"][3]})


def test_geo_filtered_votes_are_those_of_a_gallery_without_the_far_trees(bark, tmp_path):
    """Far away, a look-alike of the query's surface (its side-lit photo, nearer to the query
    than the near tree's own photo) and another surface: with the radius, every neighbour place
    goes to an admissible photo and the near tree's votes are those of a gallery of near trees."""
    store = Store(None, tmp_path / "all")
    _near_trees(store, bark)
    enroll(store, 5, FAR, {50: bark["side"][1], 51: bark["front"][4]})
    store_near = Store(None, tmp_path / "near")
    _near_trees(store_near, bark)
    admissible = admissible_image_ids(store, *NEAR, 10.0, descriptor_model=MODEL, vocabulary_version=VOCABULARY)
    assert sorted(admissible.tolist()) == [1, 2, 3, 4]
    votes = VotePrefilter(store, MODEL, 128, tmp_path / "all.votes.faiss")
    reference = VotePrefilter(store_near, MODEL, 128, tmp_path / "near.votes.faiss")
    query = bark["side"][1]
    found = votes.search(query, 200, admissible)
    expected = reference.search(query, 200)
    assert set(found.ids.tolist()) <= set(admissible.tolist()) and found.ids[0] == 2
    assert sum(len(p) for p in found.pairs.values()) == len(query) * votes.index.neighbours
    assert found.ids.tolist() == expected.ids.tolist()
    np.testing.assert_array_equal(found.votes, expected.votes)
    unfiltered = votes.search(query, 200)
    assert unfiltered.ids[0] == 50  # without the radius the far look-alike wins the votes
    dropped_after = dict(zip(unfiltered.ids.tolist(), unfiltered.votes.tolist()))
    assert dropped_after[2] < found.votes[0]  # what a post-search drop left the near tree


def test_a_vote_index_saved_in_another_space_is_rebuilt_in_the_space_asked_for(bark, tmp_path):
    store = Store(None, tmp_path / "data")
    _near_trees(store, bark)
    path = tmp_path / "votes.faiss"
    raw = VotePrefilter(store, MODEL, 128, path)
    raw._save()
    assert raw.index.space == "raw" and VoteIndex.load(path).space == "raw"
    mapped = VotePrefilter(store, MODEL, 128, path, space="rootsift")
    assert mapped.index.space == "rootsift" and mapped.index.image_ids() == {1, 2, 3, 4}
    assert mapped.status()["space"] == "rootsift"
    assert mapped.search(bark["side"][1], 3).ids[0] == 2


def test_a_vote_index_file_whose_lists_the_rule_would_not_build_is_rebuilt_when_loaded(bark, tmp_path):
    """A file of 4 IVF lists (an older rule's, or a gallery since shrunk) where the rule makes this
    gallery's index exact: rebuilt from the database, not served as it was."""
    store = Store(None, tmp_path / "data")
    _near_trees(store, bark)
    path = tmp_path / "votes.faiss"
    save_older_lists(store, bark, path)
    assert VoteIndex.load(path).needs_rebuild()
    loaded = VotePrefilter(store, MODEL, 128, path)
    assert (loaded.index.kind, loaded.index.nlist) == ("flat", 0) and loaded.index.image_ids() == {1, 2, 3, 4}
    assert json.loads(path.with_name(path.name + ".json").read_text())["kind"] == "flat"  # saved as rebuilt
    assert loaded.search(bark["side"][1], 3).ids[0] == 2


def test_each_vote_prefilter_has_its_file_and_space():
    assert votes_file(Path("d/barkid.votes.faiss"), "votes") == Path("d/barkid.votes.faiss")
    assert votes_file(Path("d/barkid.votes.faiss"), "raw-votes") == Path("d/barkid.raw-votes.faiss")
    assert prefilter_space("votes", "sift:opencv") == "rootsift"
    assert prefilter_space("raw-votes", "sift:opencv") == "raw"
    assert prefilter_space("votes", "deepbark-int8:abc") == "raw"
    assert prefilter_space("bow", "sift:opencv") is None


def test_raw_votes_take_over_the_raw_file_saved_before_vote_spaces_instead_of_rebuilding(bark, tmp_path):
    store = Store(None, tmp_path / "data")
    _near_trees(store, bark)
    old = tmp_path / "barkid.votes.faiss"
    saved = VotePrefilter(store, MODEL, 128, old)  # as a service saved it before vote spaces: raw
    saved._save()
    own = votes_file(old, "raw-votes")
    raw = VotePrefilter(store, MODEL, 128, own, "raw", also=(old,))
    assert raw.index.space == "raw" and raw.index.image_ids() == {1, 2, 3, 4} and raw.path == own
    raw.refresh()  # saves the taken-over index as its own file
    assert VoteIndex.load(own).image_ids() == {1, 2, 3, 4}
    mapped = VotePrefilter(store, MODEL, 128, old, "rootsift", also=(old,))  # another space: rebuilt
    assert mapped.index.space == "rootsift" and mapped.index.image_ids() == {1, 2, 3, 4}


def test_a_calibration_of_raw_votes_applies_to_either_vote_prefilter_of_its_space_not_to_the_bag_of_words():
    made = {"gv_alpha": 10, "gv_rho": 0.2, "descriptor_model": MODEL, "surface_photos": SURFACE_PHOTOS,
            "prefilter": "votes"}  # a record from before vote spaces: raw
    same = {"gv_alpha": 10, "gv_rho": 0.2, "descriptor_model": MODEL}
    assert calibration_applies(made, **same, prefilter="raw-votes", vote_space="raw")
    assert not calibration_applies(made, **same, prefilter="votes", vote_space="rootsift")
    assert not calibration_applies(made, **same, prefilter="bow", vote_space=None)
    assert calibration_applies(made | {"vote_space": "rootsift"}, **same, prefilter="votes", vote_space="rootsift")
    assert not calibration_applies({**made, "prefilter": "bow"}, **same, prefilter="raw-votes", vote_space="raw")
