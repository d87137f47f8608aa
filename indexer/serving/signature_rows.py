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


def _row(signature: Signature, descriptor_model: str, vocabulary_version: str | None, bow: bytes | None,
         neighbours: bytes, gv_alpha: int, image_id: int | None) -> SignatureRecord:
    rows, cols, dtype, blob = encode_descriptors(signature.descriptors)
    return SignatureRecord(
        image_id=image_id, descriptor_model=descriptor_model, vocabulary_version=vocabulary_version,
        n=len(signature.keypoints), keypoints=encode_keypoints(signature.keypoints), descriptor_rows=rows,
        descriptor_cols=cols, descriptor_dtype=dtype, descriptors=blob, bow=bow, neighbours_alpha=gv_alpha,
        neighbours=neighbours)


def signature_record(signature: Signature, maker: SignatureMaker, gv_alpha: int,
                     image_id: int | None = None) -> SignatureRecord:
    """The row of `signature` (keypoints (n, 4), descriptors (n, D) stored compact, BoW (k,)) with
    its GV neighbours (n, min(α, n - 1)) precomputed for α = `gv_alpha`; `image_id` may be set
    later (before the row is added), so that the row is encoded outside the transaction."""
    return signature_records(signature, None, maker, gv_alpha, image_id)[0]


def signature_records(signature: Signature, companion: Signature | None, maker: SignatureMaker, gv_alpha: int,
                      image_id: int | None = None) -> list[SignatureRecord]:
    """The rows of one photo: the backend's (`signature_record`) and, when there is one, the
    companion's (`SignatureMaker.signatures`): its model id and descriptors, the shared keypoints
    and GV neighbours (computed once for both), no BoW and no vocabulary (the index holds the
    backend's BoW only)."""
    neighbours = encode_neighbours(spatial_neighbours(signature.keypoints, gv_alpha))
    rows = [_row(signature, maker.descriptor_model, maker.vocabulary_version, encode_bow(signature.bow),
                 neighbours, gv_alpha, image_id)]
    if companion is not None:
        if maker.companion_model is None or companion.descriptor_model != maker.companion_model:
            raise ValueError(f"a companion row is for {maker.companion_model!r}, not {companion.descriptor_model!r}")
        rows.append(_row(companion, maker.companion_model, None, None, neighbours, gv_alpha, image_id))
    return rows


def refresh_bow(record: SignatureRecord, maker: SignatureMaker, gv_alpha: int) -> None:
    """Recompute a row's BoW with `maker`'s vocabulary from its stored descriptors, and its GV
    neighbours for α = `gv_alpha` (the keypoints and descriptors stay)."""
    record.bow = encode_bow(maker.vocabulary.bow(signature_descriptors(record), maker.descriptor_model))
    record.vocabulary_version = maker.vocabulary_version
    refresh_neighbours(record, gv_alpha)


def refresh_neighbours(record: SignatureRecord, gv_alpha: int) -> None:
    """Recompute a row's GV neighbours for α = `gv_alpha` (a companion row, which has no BoW)."""
    record.neighbours = encode_neighbours(spatial_neighbours(signature_keypoints(record), gv_alpha))
    record.neighbours_alpha = gv_alpha
