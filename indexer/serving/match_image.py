"""Pictures of verified matches: `draw_matches` (two photos side by side, a line per match) and
`enrolled_image_matches` (GV between two enrolled photos, drawn)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from sqlalchemy import select

from indexer.core.imageio import read_image
from indexer.core.matching import geometric_verification, match_table, putative_matches, similarity_check
from indexer.serving.errors import MissingSignature, UnknownImage
from indexer.store.blobs import signature_descriptors, signature_keypoints
from indexer.store.database import Store
from indexer.store.schema import ImageRecord, SignatureRecord


def _prepared(image: np.ndarray, max_side: int) -> tuple[np.ndarray, float]:
    """(H, W) or (H, W, 3) uint8 -> (h, w, 3) BGR scaled to at most max_side, and the scale."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"images must be (H, W) or (H, W, 3) uint8, got {image.dtype} {image.shape}")
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    scale = min(1.0, max_side / max(image.shape[:2]))
    if scale < 1.0:
        size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image, scale


def draw_matches(image_a: np.ndarray, image_b: np.ndarray, matches: np.ndarray, *,
                 max_side: int = 800) -> bytes:
    """A PNG of two photos side by side with a line per match.

    image_a, image_b (H, W, 3) or (H, W) uint8; matches (M, 4) rows (xa, ya, xb, yb) in each
    photo's own pixels (as `Candidate.matches`). Each photo is scaled to at most max_side pixels.
    """
    a, sa = _prepared(image_a, max_side)
    b, sb = _prepared(image_b, max_side)
    height = max(a.shape[0], b.shape[0])
    canvas = np.zeros((height, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1]:] = b
    rng = np.random.default_rng(0)
    for xa, ya, xb, yb in np.asarray(matches, np.float64).reshape(-1, 4):
        colour = tuple(int(c) for c in rng.integers(64, 256, 3))
        pa = (int(round(xa * sa)), int(round(ya * sa)))
        pb = (int(round(xb * sb)) + a.shape[1], int(round(yb * sb)))
        cv2.line(canvas, pa, pb, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, pa, 3, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, pb, 3, colour, 1, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", canvas)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()


@dataclass(frozen=True)
class ImageMatches:
    """The verified matches between two enrolled photos: how many, and the PNG that draws them."""

    count: int
    png: bytes


def _enrolled(store: Store, image_id: int, descriptor_model: str) -> tuple[ImageRecord, SignatureRecord]:
    """An image and its signature of `descriptor_model`; UnknownImage, or MissingSignature when
    it has no such signature or no stored photo."""
    with store.sessionmaker() as session:
        record = session.get(ImageRecord, image_id)
        if record is None:
            raise UnknownImage(f"image {image_id!r} does not exist")
        signature = session.scalars(select(SignatureRecord).where(
            SignatureRecord.image_id == image_id, SignatureRecord.descriptor_model == descriptor_model)).first()
    if signature is None or not record.path:
        raise MissingSignature(f"image {image_id} has no signature for {descriptor_model} or no photo")
    return record, signature


def enrolled_image_matches(store: Store, image_id: int, against: int, *, descriptor_model: str,
                           gv_alpha: int, gv_rho: float, similarity_tolerance: float | None = None) -> ImageMatches:
    """GV (α, ρ as the service scores) between the stored signatures of two enrolled images, then
    the service's similarity check (`similarity_tolerance`; None: none), drawn on their stored
    photos."""
    record_a, signature_a = _enrolled(store, image_id, descriptor_model)
    record_b, signature_b = _enrolled(store, against, descriptor_model)
    kp_a, kp_b = signature_keypoints(signature_a), signature_keypoints(signature_b)
    desc_a, desc_b = signature_descriptors(signature_a), signature_descriptors(signature_b)
    table = match_table(desc_a, desc_b, second=False)
    pairs = geometric_verification(kp_a, desc_a, kp_b, desc_b, gv_alpha, gv_rho, True, table=table).pairs
    if similarity_tolerance is not None:
        mutual = putative_matches(desc_a, desc_b, True, table=table).pairs
        pairs = similarity_check(kp_a, kp_b, pairs, mutual, similarity_tolerance).pairs
    coords = (np.concatenate([kp_a[pairs[:, 0], :2], kp_b[pairs[:, 1], :2]], axis=1) if len(pairs)
              else np.zeros((0, 4)))
    png = draw_matches(read_image(store.data_dir / record_a.path), read_image(store.data_dir / record_b.path), coords)
    return ImageMatches(count=len(pairs), png=png)
