"""Visual vocabulary and TF-IDF Bag of Words (thesis §1.4, §2.8).

k-means (k = 1000, `faiss.Kmeans`, fixed seed) over descriptors of training photos, subsampled to a
cap for speed; IDF over the training photos (eq. 1.2): idf_z = log(|T| / m_z), m_z the number of
training photos with at least one descriptor assigned to word z; TF of a photo (eq. 1.1):
tf_z = n_z / |V|. The BoW is tf · idf, l2-normalised, so that ||b_q - b_i||² ranks like the cosine.

A vocabulary belongs to one descriptor model: it refuses to build a BoW from another model's
descriptors. Its version id hashes its centroids, IDF, parameters and model id.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import faiss
import numpy as np

from indexer.core.files import write_durable

VOCABULARY_FORMAT = "barkid-vocabulary/1"


def _index(centroids: np.ndarray) -> faiss.IndexFlatL2:
    index = faiss.IndexFlatL2(int(centroids.shape[1]))
    index.add(np.ascontiguousarray(centroids, np.float32))
    return index


def assign_words(index: faiss.Index, descriptors: np.ndarray) -> np.ndarray:
    """Nearest visual word of each descriptor. descriptors (N, D) -> (N,) int64."""
    d = np.ascontiguousarray(descriptors, np.float32)
    if len(d) == 0:
        return np.zeros(0, np.int64)
    _, words = index.search(d, 1)
    return words[:, 0].astype(np.int64)


def inverse_document_frequency(word_sets: Sequence[np.ndarray], k: int) -> np.ndarray:
    """IDF (thesis eq. 1.2) from the visual words of each training photo.

    word_sets: one (N_i,) int array per photo -> (k,) float32, idf_z = log(|T| / m_z). A word no
    training photo holds (m_z = 0) gets log(|T|), the weight of a word seen once.
    """
    n_docs = len(word_sets)
    if n_docs == 0:
        raise ValueError("IDF needs at least one training photo")
    present = np.zeros(k, np.int64)
    for words in word_sets:
        present[np.unique(np.asarray(words, np.int64))] += 1
    return np.log(n_docs / np.maximum(present, 1)).astype(np.float32)


def term_frequency(words: np.ndarray, k: int) -> np.ndarray:
    """TF (thesis eq. 1.1): tf_z = n_z / |V|. words (N,) -> (k,) float32 (zeros when N = 0)."""
    words = np.asarray(words, np.int64)
    counts = np.bincount(words, minlength=k).astype(np.float32)
    return counts / max(len(words), 1)


def l2_normalise(vector: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    return (vector / norm).astype(np.float32) if norm > 0 else vector.astype(np.float32)


def _version(centroids: np.ndarray, idf: np.ndarray, descriptor_model: str, params: dict) -> str:
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(centroids, np.float32).tobytes())
    digest.update(np.ascontiguousarray(idf, np.float32).tobytes())
    digest.update(descriptor_model.encode())
    digest.update(json.dumps(params, sort_keys=True).encode())
    return digest.hexdigest()[:12]


@dataclass
class Vocabulary:
    """centroids (k, D) float32; idf (k,) float32; version: hash id; descriptor_model: the model
    whose descriptors it was built from; params: how it was built (k, seed, counts, ...)."""

    centroids: np.ndarray
    idf: np.ndarray
    version: str
    descriptor_model: str
    params: dict = field(default_factory=dict)
    _faiss: faiss.Index | None = field(default=None, repr=False, compare=False)

    @classmethod
    def from_centroids(cls, centroids: np.ndarray, idf: np.ndarray, descriptor_model: str,
                       params: dict | None = None) -> Vocabulary:
        centroids = np.ascontiguousarray(centroids, np.float32)
        idf = np.ascontiguousarray(idf, np.float32)
        if centroids.ndim != 2 or idf.shape != (len(centroids),):
            raise ValueError(f"centroids (k, D) and idf (k,) expected, got {centroids.shape}, {idf.shape}")
        params = dict(params or {})
        return cls(centroids, idf, _version(centroids, idf, descriptor_model, params), descriptor_model, params)

    @property
    def k(self) -> int:
        return int(len(self.centroids))

    @property
    def dim(self) -> int:
        return int(self.centroids.shape[1])

    def _check(self, descriptors: np.ndarray, descriptor_model: str | None) -> np.ndarray:
        if descriptor_model is not None and descriptor_model != self.descriptor_model:
            raise ValueError(f"vocabulary {self.version} was built for {self.descriptor_model!r}; "
                             f"refusing descriptors of {descriptor_model!r}")
        d = np.asarray(descriptors, np.float32)
        if d.ndim != 2 or (len(d) and d.shape[1] != self.dim):
            raise ValueError(f"descriptors must be (N, {self.dim}), got shape {d.shape}")
        return d.reshape(-1, self.dim)

    def assign(self, descriptors: np.ndarray, descriptor_model: str | None = None) -> np.ndarray:
        """Visual word of each descriptor. (N, D) -> (N,) int64."""
        d = self._check(descriptors, descriptor_model)
        if self._faiss is None:
            self._faiss = _index(self.centroids)
        return assign_words(self._faiss, d)

    def bow(self, descriptors: np.ndarray, descriptor_model: str | None = None) -> np.ndarray:
        """TF-IDF BoW of one photo's descriptors, l2-normalised. (N, D) -> (k,) float32
        (all zeros for a photo without descriptors)."""
        tfidf = term_frequency(self.assign(descriptors, descriptor_model), self.k) * self.idf
        return l2_normalise(tfidf)

    def save(self, path: str | Path) -> Path:
        """Write a .npz (atomically) holding centroids, idf, version, model id and params."""
        path = Path(path)
        buffer = io.BytesIO()
        np.savez(buffer, format=VOCABULARY_FORMAT, centroids=self.centroids, idf=self.idf,
                 version=self.version, descriptor_model=self.descriptor_model,
                 params=json.dumps(self.params, sort_keys=True))
        write_durable(path, buffer.getvalue())
        return path

    @classmethod
    def load(cls, path: str | Path) -> Vocabulary:
        """Read a vocabulary .npz; a file whose content does not match its version id is refused."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                fmt = str(data["format"])
                fields = {name: data[name] for name in ("centroids", "idf", "version", "descriptor_model", "params")}
        except (OSError, KeyError, ValueError, EOFError) as error:
            raise ValueError(f"cannot read vocabulary {path}: {error}") from error
        if fmt != VOCABULARY_FORMAT:
            raise ValueError(f"{path} is not a {VOCABULARY_FORMAT} file (format {fmt!r})")
        try:
            params = json.loads(str(fields["params"]))
        except json.JSONDecodeError as error:
            raise ValueError(f"cannot read vocabulary {path}: bad params: {error}") from error
        vocabulary = cls.from_centroids(fields["centroids"], fields["idf"], str(fields["descriptor_model"]), params)
        stored = str(fields["version"])
        if vocabulary.version != stored:
            raise ValueError(f"vocabulary {path} is damaged: content hash {vocabulary.version} "
                             f"differs from its version id {stored}")
        return vocabulary


def train_vocabulary(descriptor_sets: Sequence[np.ndarray], k: int = 1000, seed: int = 0,
                     descriptor_model: str = "", max_descriptors: int = 200_000,
                     niter: int = 20, nredo: int = 1) -> Vocabulary:
    """k-means vocabulary from the descriptors of training photos, with TF-IDF weights.

    descriptor_sets: one (N_i, D) float32 array per training photo. At most `max_descriptors`
    rows (drawn with `seed`) feed the clustering; all of them feed the IDF. `nredo` > 1 keeps
    the best of that many k-means runs (lowest objective).
    """
    if not descriptor_model:
        raise ValueError("train_vocabulary needs the descriptor_model id of the descriptors")
    sets = [np.asarray(d, np.float32) for d in descriptor_sets]
    if not sets:
        raise ValueError("no training photos for the vocabulary")
    dims = {d.shape[1] for d in sets if d.ndim == 2 and len(d)}
    if len(dims) != 1:
        raise ValueError(f"training descriptors must share one dimension, got {sorted(dims)}")
    dim = dims.pop()
    stacked = np.concatenate([d for d in sets if len(d)], axis=0)
    if len(stacked) < k:
        raise ValueError(f"k-means with k={k} needs at least {k} training descriptors, got {len(stacked)}")
    rng = np.random.default_rng(seed)
    sample = stacked
    if len(stacked) > max_descriptors:
        sample = stacked[np.sort(rng.choice(len(stacked), max_descriptors, replace=False))]
    kmeans = faiss.Kmeans(dim, k, niter=niter, nredo=nredo, seed=seed, verbose=False,
                          max_points_per_centroid=max(256, -(-len(sample) // k)))
    kmeans.train(np.ascontiguousarray(sample, np.float32))
    centroids = np.ascontiguousarray(kmeans.centroids, np.float32)
    index = _index(centroids)
    idf = inverse_document_frequency([assign_words(index, d) for d in sets], k)
    params = {"k": k, "seed": seed, "niter": niter, "nredo": nredo, "n_photos": len(sets),
              "n_descriptors": int(len(stacked)), "n_clustered": int(len(sample))}
    return Vocabulary.from_centroids(centroids, idf, descriptor_model, params)
