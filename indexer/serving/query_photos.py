"""The photos of one identification: up to `MAX_QUERY_PHOTOS` of the same surface, answered as one."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from indexer.core.signatures import Signature
from indexer.serving.photo_checks import PhotoMeasures

# Photos of one surface in one identification: a second (or third) photo from another angle or
# distance lifts the right tree where one photo is not enough (docs/eval/field_photos.md); each
# one costs a signature and a GV pass.
MAX_QUERY_PHOTOS = 5


@dataclass(frozen=True)
class QueryPhoto:
    """One query photo: its bytes (kept for the identification log; None when only decoded), or
    the decoded image (H, W, 3) uint8 BGR or (H, W) grey, an optional mask (H, W) uint8, its name for messages."""

    image_bytes: bytes | None
    image: np.ndarray | None = None
    mask: np.ndarray | None = None
    name: str = "upload"


@dataclass(frozen=True)
class QuerySignature:
    """A query photo's signatures ready to search: the backend's (with BoW), the companion's (or
    None), the keypoints' spatial neighbours (N, α) for GV, the photo's (width, height) and its
    measures (`photo_checks`; None when not measured)."""

    signature: Signature
    companion: Signature | None
    neighbours: np.ndarray
    size: tuple[int, int]
    measures: PhotoMeasures | None = None
