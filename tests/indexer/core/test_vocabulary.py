"""Vocabulary: TF-IDF on a hand-made example with known values (thesis eq. 1.1-1.2), k-means with
FAISS, l2-normalised BoW, save / load with a version id, refusal of another model's descriptors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from indexer.core.vocabulary import Vocabulary, inverse_document_frequency, term_frequency, train_vocabulary

CENTROIDS = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], np.float32)


def _near(words: list[int], seed: int) -> np.ndarray:
    """2-D descriptors close to the given centroids. -> (len(words), 2) float32."""
    rng = np.random.default_rng(seed)
    return (CENTROIDS[words] + rng.normal(0, 0.3, (len(words), 2))).astype(np.float32)


# Four training photos: words {0,0,1}, {0,2}, {0}, {1,1}.
TRAINING_WORDS = [[0, 0, 1], [0, 2], [0], [1, 1]]
# Word z appears in m_z photos: m = (3, 2, 1), |T| = 4.
EXPECTED_IDF = np.array([math.log(4 / 3), math.log(4 / 2), math.log(4 / 1)], np.float32)


def test_tf_idf_of_a_hand_made_example():
    idf = inverse_document_frequency([np.array(w) for w in TRAINING_WORDS], k=3)
    assert np.allclose(idf, EXPECTED_IDF)
    vocabulary = Vocabulary.from_centroids(CENTROIDS, idf, descriptor_model="toy:1")
    query = _near([0, 1, 1, 2], seed=1)  # tf = (1/4, 2/4, 1/4)
    assert np.array_equal(vocabulary.assign(query), [0, 1, 1, 2])
    assert np.allclose(term_frequency(vocabulary.assign(query), 3), [0.25, 0.5, 0.25])
    tfidf = np.array([0.25 * math.log(4 / 3), 0.5 * math.log(2), 0.25 * math.log(4)])
    expected = tfidf / np.linalg.norm(tfidf)
    bow = vocabulary.bow(query)
    assert bow.dtype == np.float32 and bow.shape == (3,)
    assert np.allclose(bow, expected, atol=1e-6)
    assert np.isclose(np.linalg.norm(bow), 1.0)
    # A word present in every training photo weighs nothing; a photo without descriptors: zeros.
    assert np.allclose(inverse_document_frequency([np.array([0, 1]), np.array([0])], 2), [0.0, math.log(2)])
    assert np.array_equal(vocabulary.bow(np.zeros((0, 2), np.float32)), np.zeros(3, np.float32))


def test_kmeans_vocabulary_recovers_the_clusters_and_their_idf():
    sets = [_near(words * 20, seed) for seed, words in enumerate(TRAINING_WORDS)]
    vocabulary = train_vocabulary(sets, k=3, seed=0, descriptor_model="toy:1", nredo=5)
    # Map each true centroid to the learned word nearest to it.
    learned = vocabulary.assign(CENTROIDS)
    assert sorted(learned.tolist()) == [0, 1, 2]
    assert np.allclose(vocabulary.centroids[learned], CENTROIDS, atol=0.2)
    assert np.allclose(vocabulary.idf[learned], EXPECTED_IDF, atol=1e-6)
    assert vocabulary.params["n_photos"] == 4 and vocabulary.params["k"] == 3
    again = train_vocabulary(sets, k=3, seed=0, descriptor_model="toy:1", nredo=5)
    assert again.version == vocabulary.version  # same data, same seed: same vocabulary


def test_bow_of_real_sized_descriptors_is_l2_normalised():
    rng = np.random.default_rng(0)
    sets = [rng.random((300, 128)).astype(np.float32) for _ in range(8)]
    vocabulary = train_vocabulary(sets, k=50, seed=0, descriptor_model="toy:128", max_descriptors=1500)
    assert vocabulary.centroids.shape == (50, 128) and vocabulary.params["n_clustered"] == 1500
    bows = np.stack([vocabulary.bow(d) for d in sets])
    assert bows.shape == (8, 50) and bows.dtype == np.float32
    assert np.allclose(np.linalg.norm(bows, axis=1), 1.0, atol=1e-6)
    assert (bows >= 0).all()


def test_save_load_keeps_the_version_and_refuses_a_damaged_file(tmp_path):
    idf = inverse_document_frequency([np.array(w) for w in TRAINING_WORDS], k=3)
    vocabulary = Vocabulary.from_centroids(CENTROIDS, idf, "toy:1", {"k": 3, "seed": 0})
    path = vocabulary.save(tmp_path / "vocabulary.npz")
    loaded = Vocabulary.load(path)
    assert loaded.version == vocabulary.version and loaded.descriptor_model == "toy:1"
    assert loaded.params == {"k": 3, "seed": 0}
    assert np.array_equal(loaded.centroids, CENTROIDS) and np.array_equal(loaded.idf, idf)
    # The version follows the content, the parameters and the model.
    assert Vocabulary.from_centroids(CENTROIDS + 1, idf, "toy:1", {"k": 3, "seed": 0}).version != vocabulary.version
    assert Vocabulary.from_centroids(CENTROIDS, idf, "toy:1", {"k": 3, "seed": 1}).version != vocabulary.version
    assert Vocabulary.from_centroids(CENTROIDS, idf, "toy:2", {"k": 3, "seed": 0}).version != vocabulary.version
    with np.load(path) as data:
        fields = dict(data)
    fields["idf"] = fields["idf"] * 2
    np.savez(tmp_path / "tampered.npz", **fields)
    with pytest.raises(ValueError, match="damaged"):
        Vocabulary.load(tmp_path / "tampered.npz")
    (tmp_path / "garbage.npz").write_bytes(b"not a vocabulary")
    with pytest.raises(ValueError, match="cannot read"):
        Vocabulary.load(tmp_path / "garbage.npz")


def test_descriptors_of_another_model_or_shape_are_refused():
    vocabulary = Vocabulary.from_centroids(CENTROIDS, EXPECTED_IDF, "sift:opencv-5.1.0")
    with pytest.raises(ValueError, match="refusing descriptors of 'rootsift"):
        vocabulary.bow(_near([0, 1], 0), descriptor_model="rootsift:opencv-5.1.0")
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        vocabulary.bow(np.zeros((4, 3), np.float32))
    with pytest.raises(ValueError, match="at least 10 training descriptors"):
        train_vocabulary([_near([0, 1], 0)], k=10, descriptor_model="toy:1")
    with pytest.raises(ValueError, match="descriptor_model"):
        train_vocabulary([_near([0, 1, 2], 0)], k=2)
