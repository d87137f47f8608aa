"""Signature rows: a computed signature as a `SignatureRecord`, and a row's BoW brought up to a
new vocabulary — every write of the signatures table's arrays goes through `store.blobs`."""

from __future__ import annotations

from indexer.core.matching import spatial_neighbours
from indexer.core.signatures import Signature
from indexer.serving.signature_maker import SignatureMaker
from indexer.store.blobs import (
    encode_bow,
    encode_descriptors,
    encode_keypoints,
    encode_neighbours,
    signature_descriptors,
    signature_keypoints,
)
from indexer.store.schema import SignatureRecord


def signature_record(signature: Signature, maker: SignatureMaker, gv_alpha: int,
                     image_id: int | None = None) -> SignatureRecord:
    """The row of `signature` (keypoints (n, 4), descriptors (n, D) stored compact, BoW (k,)) with
    its GV neighbours (n, min(α, n - 1)) precomputed for α = `gv_alpha`; `image_id` may be set
    later (before the row is added), so that the row is encoded outside the transaction."""
    rows, cols, dtype, blob = encode_descriptors(signature.descriptors)
    return SignatureRecord(
        image_id=image_id, descriptor_model=maker.descriptor_model,
        vocabulary_version=maker.vocabulary_version, n=len(signature.keypoints),
        keypoints=encode_keypoints(signature.keypoints), descriptor_rows=rows,
        descriptor_cols=cols, descriptor_dtype=dtype, descriptors=blob,
        bow=encode_bow(signature.bow), neighbours_alpha=gv_alpha,
        neighbours=encode_neighbours(spatial_neighbours(signature.keypoints, gv_alpha)))


def refresh_bow(record: SignatureRecord, maker: SignatureMaker, gv_alpha: int) -> None:
    """Recompute a row's BoW with `maker`'s vocabulary from its stored descriptors, and its GV
    neighbours for α = `gv_alpha` (the keypoints and descriptors stay)."""
    record.bow = encode_bow(maker.vocabulary.bow(signature_descriptors(record), maker.descriptor_model))
    record.vocabulary_version = maker.vocabulary_version
    record.neighbours = encode_neighbours(spatial_neighbours(signature_keypoints(record), gv_alpha))
    record.neighbours_alpha = gv_alpha
