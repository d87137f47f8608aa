"""A vote gallery on a real store: SIFT descriptors of rendered bark under two lights, and trees
enrolled as signature rows (no photo files) so the vote index can be built from the database."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from indexer.core.imageio import decode_image
from indexer.core.signatures import compute_signature, make_backend, preset
from indexer.store.blobs import encode_bow, encode_descriptors, encode_keypoints
from indexer.store.database import Store
from indexer.store.schema import ImageRecord, SignatureRecord, Surface, Tree
from indexer.store.vote_index import VoteIndex
from indexer.synth.cropped import Shot, render_cropped_surface

MODEL, VOCABULARY = "sift:test", "vocabulary:test"
SURFACES = 5


def render_bark(surfaces: int = SURFACES) -> dict[str, list[np.ndarray]]:
    """SIFT descriptors (n, 128) of rendered surfaces: 'front' and 'side' (another lamp and pose)."""
    backend, conf = make_backend("sift"), preset("sift")
    out: dict[str, list[np.ndarray]] = {"front": [], "side": []}
    for index in range(surfaces):
        _, photos = render_cropped_surface(6, index, [Shot("standard", "front", 0), Shot("standard", "left", 1)])
        for name, data in zip(("front", "side"), photos):
            image = decode_image(data, max_side=conf.max_side)
            out[name].append(compute_signature(image, None, backend, conf).descriptors.astype(np.float32))
    return out


def enroll(store: Store, tree_id: int, place: tuple[float, float] | None, photos: dict[int, np.ndarray]) -> None:
    """One tree at `place` (None: no location) with photos image id -> descriptors (n, 128)."""
    with store.session() as session:
        lat, lon = place if place is not None else (None, None)
        session.add(Tree(id=tree_id, external_ref=f"tree-{tree_id}", latitude=lat, longitude=lon))
        session.flush()
        session.add(Surface(id=tree_id, tree_id=tree_id, label=f"tree-{tree_id}_frame-1"))
        session.flush()
        for image_id, descriptors in photos.items():
            session.add(ImageRecord(id=image_id, surface_id=tree_id, path=f"{image_id}.jpg", sha256=f"{image_id:064d}",
                                    width=10, height=10, bytes=1))
            rows, cols, dtype, blob = encode_descriptors(descriptors)
            session.add(SignatureRecord(image_id=image_id, descriptor_model=MODEL, vocabulary_version=VOCABULARY,
                                        n=len(descriptors),
                                        keypoints=encode_keypoints(np.zeros((len(descriptors), 4), np.float32)),
                                        descriptor_rows=rows, descriptor_cols=cols, descriptor_dtype=dtype,
                                        descriptors=blob, bow=encode_bow(np.ones(4, np.float32))))
        store.bump_index_generation(session)


def save_older_lists(store: Store, bark: dict[str, list[np.ndarray]], path: Path, trees=(1, 2, 3, 4)) -> None:
    """A vote index file of 4 IVF lists over the front photos of `trees` (photo t: surface t − 1),
    at the store's generation, where the rule makes so small a gallery's index exact: a file of an
    older rule's lists, which `needs_rebuild`."""
    old = VoteIndex(128, path, flat_max=10, pq_m=8)
    old.reset(4, np.concatenate(bark["front"]))
    for tree in trees:
        old.add(tree, bark["front"][tree - 1])
    old.generation, old.tag = store.index_generation(), MODEL
    old.save()
