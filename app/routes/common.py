"""Shared pieces of the catalogue routes: checked photo uploads, all-or-nothing enrollment, row views."""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi import Request, UploadFile
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from sqlalchemy.orm import Session

from app.idempotency_middleware import held_claim, stored_headers
from app.problems import BadRequest, RepeatedPhoto, TooManyPhotos
from app.prometheus import Metrics
from app.schemas import ImageOut, SurfaceOut, TreeOut
from app.settings import Settings
from app.uploads import decode_photo, read_photo_bytes
from indexer.core.channels import GREY
from indexer.core.files import sha256_bytes
from indexer.serving.admission import SignatureSlots
from indexer.serving.enrollment import InTransaction, NewSurface, PhotoToEnroll
from indexer.serving.identifier import Identifier
from indexer.store.idempotency import forget_answer, record_answer
from indexer.store.schema import ImageRecord, Surface, Tree

# Keep decoded photos of one request in memory up to this many pixels (else decode them again).
KEEP_DECODED_PIXELS = 100_000_000


@dataclass
class CheckedPhoto:
    """An uploaded photo that decoded fine: its bytes, name and (when kept) its grey pixels (H, W),
    or colour (H, W, 3) for a colour channel (`app.uploads.decode_photo`)."""

    name: str
    data: bytes
    image: np.ndarray | None


def check_photos(uploads: list[UploadFile], settings: Settings, max_side: int | None = None, *,
                 max_photos: int | None = None, field: str = "photos", slots: SignatureSlots | None = None,
                 channel: str = GREY) -> list[CheckedPhoto]:
    """Read and decode every photo of a request before anything is written (each decode counted by
    `slots`, the route's held signature slot).

    413 / 415 / 400 for the first photo over the limits, in a refused format, empty, truncated or not
    an image; 413 too-many-photos over `max_photos` (default: the setting `max_photos_per_request`);
    400 repeated-photo when the same photo is sent twice; 422 photo-without-colour for a grey photo
    when the signature's `channel` needs colour. `field`: the form field, for messages.
    """
    limit = settings.max_photos_per_request if max_photos is None else max_photos
    if not uploads:
        raise BadRequest(f"no photos: send one or more files in the `{field}` field")
    if len(uploads) > limit:
        raise TooManyPhotos(f"at most {limit} photos per request", max_photos=limit)
    checked: list[CheckedPhoto] = []
    seen: dict[str, str] = {}
    kept_pixels = 0
    for upload in uploads:
        name = upload.filename or f"photo-{len(checked) + 1}"
        data = read_photo_bytes(upload, settings.max_upload_bytes)
        digest = sha256_bytes(data)
        if digest in seen:
            raise RepeatedPhoto(f"{name}: same photo as {seen[digest]} in this request")
        seen[digest] = name
        with slots.decoding() if slots is not None else nullcontext():
            image = decode_photo(data, name, settings.max_pixels, max_side, channel)
        kept_pixels += image.shape[0] * image.shape[1]
        checked.append(CheckedPhoto(name, data, image if kept_pixels <= KEEP_DECODED_PIXELS else None))
    return checked


class AnswerWithWrite:
    """A route's answer built inside its write's transaction and, when the request carries an
    Idempotency-Key, stored there too: a process killed at any instant leaves either no write or
    the write with its answer, so the retry creates it whole or replays it, never a 409.

    `build(session, written)` makes the answer's model from the flushed rows (`written`: what the
    write passes, e.g. the new image ids or row); `headers(written)` the answer's own headers;
    `response` is the JSON answer once committed (the same bytes a replay sends). The write calls
    `record(session, written)` in its transaction (or takes `in_transaction()`, an enrollment's)."""

    def __init__(self, request: Request, status: int, build: Callable[[Session, Any], BaseModel],
                 headers: Callable[[Any], dict[str, str]] | None = None) -> None:
        self.claim = held_claim(request.scope)
        self.status = status
        self.build = build
        self.headers = headers
        self.response: JSONResponse | None = None

    def record(self, session: Session, written: Any) -> None:
        """Build the answer from `written` in the write's `session`, and store it under the key."""
        response = JSONResponse(self.build(session, written).model_dump(mode="json"), status_code=self.status,
                                headers=self.headers(written) if self.headers is not None else None)
        if self.claim is not None:
            record_answer(session, *self.claim, self.status, stored_headers(response.raw_headers), bytes(response.body))
        self.response = response

    def _undo(self, session: Session) -> None:
        self.response = None
        if self.claim is not None:
            forget_answer(session, *self.claim)

    def in_transaction(self) -> InTransaction:
        return InTransaction(self.record, self._undo)


def enroll_all(
    identifier: Identifier, surface: int | NewSurface, photos: list[CheckedPhoto], metrics: Metrics, *,
    source: str = "api", allow_duplicate: bool = True, answer: AnswerWithWrite | None = None
) -> list[int]:
    """Enroll every photo on the surface `surface` (an id, or a `NewSurface` created with them) in
    one transaction, or none (`Identifier.enroll_images`): a request cut off at any point leaves all
    or nothing, and `answer` commits with it, so its retry replays or creates it whole. Returns the
    new image ids in upload order. `allow_duplicate`: photos already enrolled on another surface
    are accepted."""
    started = time.perf_counter()
    try:
        enrolled = identifier.enroll_images(
            surface, [PhotoToEnroll(photo.data, photo.name, photo.image) for photo in photos],
            allow_duplicate=allow_duplicate, with_commit=None if answer is None else answer.in_transaction())
    except BaseException:
        metrics.enroll_failures.labels(source=source).inc(len(photos))
        raise
    for _ in enrolled:  # the histogram is per photo: each gets its share of the transaction
        metrics.enroll_seconds.observe((time.perf_counter() - started) / len(enrolled))
    metrics.enrolled_images.labels(source=source).inc(len(enrolled))
    return enrolled


def image_out(row: ImageRecord) -> ImageOut:
    return ImageOut(
        id=row.id,
        surface_id=row.surface_id,
        sha256=row.sha256,
        file_name=row.file_name,
        width=row.width,
        height=row.height,
        bytes=row.bytes,
        created=row.created,
    )


def surface_out(row: Surface, image_count: int) -> SurfaceOut:
    return SurfaceOut(id=row.id, tree_id=row.tree_id, label=row.label, created=row.created, image_count=image_count)


def tree_out(row: Tree, counts: tuple[int, int]) -> TreeOut:
    return TreeOut(
        id=row.id,
        external_ref=row.external_ref,
        species=row.species,
        latitude=row.latitude,
        longitude=row.longitude,
        metadata=row.metadata_ or {},
        created=row.created,
        updated_at=row.updated_at or row.created,
        version=row.version or 1,
        surface_count=counts[0],
        image_count=counts[1],
    )
