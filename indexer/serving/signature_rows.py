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


def companion_record(signature: Signature, maker: SignatureMaker, gv_alpha: int,
                     image_id: int | None = None) -> SignatureRecord:
    """The row of the companion's signature (`SignatureMaker.signatures`): its model id, its
    descriptors (n, D) compact, the shared keypoints (n, 4) and GV neighbours; no BoW and no
    vocabulary (the index holds the backend's BoW only)."""
    if maker.companion_model is None or signature.descriptor_model != maker.companion_model:
        raise ValueError(f"a companion row is for {maker.companion_model!r}, not {signature.descriptor_model!r}")
    rows, cols, dtype, blob = encode_descriptors(signature.descriptors)
    return SignatureRecord(
        image_id=image_id, descriptor_model=maker.companion_model, vocabulary_version=None,
        n=len(signature.keypoints), keypoints=encode_keypoints(signature.keypoints), descriptor_rows=rows,
        descriptor_cols=cols, descriptor_dtype=dtype, descriptors=blob, bow=None, neighbours_alpha=gv_alpha,
        neighbours=encode_neighbours(spatial_neighbours(signature.keypoints, gv_alpha)))


def signature_records(signature: Signature, companion: Signature | None, maker: SignatureMaker, gv_alpha: int,
                      image_id: int | None = None) -> list[SignatureRecord]:
    """The rows of one photo: the backend's (`signature_record`) and the companion's when there
    is one (`companion_record`)."""
    rows = [signature_record(signature, maker, gv_alpha, image_id)]
    if companion is not None:
        rows.append(companion_record(companion, maker, gv_alpha, image_id))
    return rows


def refresh_bow(record: SignatureRecord, maker: SignatureMaker, gv_alpha: int) -> None:
    """Recompute a row's BoW with `maker`'s vocabulary from its stored descriptors, and its GV
    neighbours for α = `gv_alpha` (the keypoints and descriptors stay)."""
    record.bow = encode_bow(maker.vocabulary.bow(signature_descriptors(record), maker.descriptor_model))
    record.vocabulary_version = maker.vocabulary_version
    record.neighbours = encode_neighbours(spatial_neighbours(signature_keypoints(record), gv_alpha))
    record.neighbours_alpha = gv_alpha


def refresh_neighbours(record: SignatureRecord, gv_alpha: int) -> None:
    """Recompute a row's GV neighbours for α = `gv_alpha` (a companion row, which has no BoW)."""
    record.neighbours = encode_neighbours(spatial_neighbours(signature_keypoints(record), gv_alpha))
    record.neighbours_alpha = gv_alpha
