"""The enrolled signatures of a query's BoW candidates, as geometric verification needs them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy import select

from indexer.store.blobs import decode_bow, decode_descriptors, decode_keypoints, decode_neighbours
from indexer.store.database import Store
from indexer.store.schema import ImageRecord, SignatureBow, SignatureRecord, Surface, Tree


@dataclass
class CandidateSignature:
    """What GV needs of one enrolled image (decoded from its signature row), and where it belongs."""

    image_id: int
    surface_id: int
    surface_label: str
    tree_id: int
    tree_ref: str
    keypoints: np.ndarray  # (n, 4) float32
    descriptors: np.ndarray  # (n, D) as stored (uint8 / float16 / float32)
    neighbours: np.ndarray | None  # (n, a) int32, a = min(alpha, n - 1), or None


def load_candidates(store: Store, image_ids: np.ndarray, *, descriptor_model: str,
                    gv_alpha: int) -> dict[int, CandidateSignature]:
    """image id -> its signature of `descriptor_model`, for the ids (n,) found by the BoW search.

    Only the columns GV reads are selected (one query). The descriptors keep their stored dtype
    so that GV casts them to float32 once, inside its GEMM buffer; stored neighbours are used
    when they were computed for `gv_alpha` (else None: GV computes them)."""
    if not len(image_ids):
        return {}
    query = (select(SignatureRecord.image_id, SignatureRecord.n, SignatureRecord.keypoints,
                    SignatureRecord.descriptor_rows, SignatureRecord.descriptor_cols,
                    SignatureRecord.descriptor_dtype, SignatureRecord.descriptors,
                    SignatureRecord.neighbours_alpha, SignatureRecord.neighbours,
                    ImageRecord.surface_id, Surface.label, Surface.tree_id, Tree.external_ref)
             .join(ImageRecord, SignatureRecord.image_id == ImageRecord.id)
             .join(Surface, ImageRecord.surface_id == Surface.id)
             .join(Tree, Surface.tree_id == Tree.id)
             .where(SignatureRecord.descriptor_model == descriptor_model,
                    SignatureRecord.image_id.in_([int(i) for i in image_ids])))
    with store.sessionmaker() as session:
        rows = session.execute(query).all()
    out: dict[int, CandidateSignature] = {}
    for r in rows:
        neighbours = None
        if r.neighbours is not None and r.neighbours_alpha == gv_alpha:
            neighbours = decode_neighbours(r.neighbours, r.n)
        out[int(r.image_id)] = CandidateSignature(
            int(r.image_id), int(r.surface_id), r.label, int(r.tree_id), r.external_ref,
            decode_keypoints(r.keypoints, r.n),
            decode_descriptors(r.descriptor_rows, r.descriptor_cols, r.descriptor_dtype, r.descriptors,
                               as_stored=True),
            neighbours)
    return out


def other_photos(store: Store, surface_ids: list[int], known: set[int], *, descriptor_model: str,
                 per_surface: int, admissible: np.ndarray | None = None,
                 query_bow: np.ndarray | None = None) -> dict[int, float]:
    """Enrolled photos of `surface_ids` with a signature of `descriptor_model` that are not in
    `known` (the photos verified already): at most `per_surface` per surface, the earliest
    enrolled first, and only `admissible` ones (n,) when given. Returns image id -> its BoW
    cosine with `query_bow` (k,) (0.0 without one, or for a row without a BoW). Two reads: the
    ids, then the BoWs of the chosen ones only."""
    if not surface_ids or per_surface < 1:
        return {}
    ids = (select(SignatureRecord.image_id, ImageRecord.surface_id)
           .join(ImageRecord, SignatureRecord.image_id == ImageRecord.id)
           .where(SignatureRecord.descriptor_model == descriptor_model,
                  ImageRecord.surface_id.in_([int(s) for s in surface_ids]))
           .order_by(ImageRecord.surface_id, SignatureRecord.image_id))
    allowed = None if admissible is None else {int(i) for i in admissible}
    taken: dict[int, int] = {}
    chosen: list[int] = []
    with store.sessionmaker() as session:
        for image_id, surface_id in session.execute(ids):
            image_id = int(image_id)
            if image_id in known or (allowed is not None and image_id not in allowed):
                continue
            if taken.get(surface_id, 0) < per_surface:
                taken[surface_id] = taken.get(surface_id, 0) + 1
                chosen.append(image_id)
        out = dict.fromkeys(chosen, 0.0)
        if query_bow is not None and chosen:
            bows = select(SignatureRecord.image_id, SignatureBow.bow).join(
                SignatureBow, SignatureBow.signature_id == SignatureRecord.id).where(
                SignatureRecord.descriptor_model == descriptor_model, SignatureRecord.image_id.in_(chosen))
            for image_id, bow in session.execute(bows):
                if bow is not None:
                    stored = decode_bow(bow)
                    if stored.shape == np.shape(query_bow):
                        out[int(image_id)] = float(np.dot(stored, query_bow))
    return out
