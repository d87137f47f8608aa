"""Kept identifications: the query photo of an identification is kept for a while (the retention
setting) so that its matches with an enrolled photo can be drawn afterwards.

The verified matches themselves are in the identification's logged result (per candidate, rows
(x_query, y_query, x_enrolled, y_enrolled) in each photo's own pixels); drawing needs only the two
photos, with `match_image.draw_matches`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from indexer.core.files import sha256_bytes, write_durable
from indexer.core.imageio import read_image
from indexer.serving.errors import MissingSignature, UnknownImage
from indexer.serving.match_image import draw_matches
from indexer.serving.storage_full import storage_full_guard
from indexer.store.database import Store
from indexer.store.schema import IdentificationCandidate, IdentificationLog

if TYPE_CHECKING:  # annotations only
    from indexer.serving.query_photos import QueryPhoto
    from indexer.serving.results import IdentifyResult

PHOTO_DIR = "identifications"
# Expired photos removed per identification, so a backlog never holds one request up for long.
PURGE_BATCH = 50


def keep_query_photo(store: Store, data: bytes, name: str) -> str:
    """Write the query photo under <data_dir>/identifications/ (durably; named by its SHA-256, so
    the same photo sent twice is one file). Returns its path relative to the data dir."""
    suffix = Path(name).suffix.lower()[:8] if Path(name).suffix else ""
    relative = Path(PHOTO_DIR) / f"{sha256_bytes(data)}{suffix if suffix.isascii() else ''}"
    write_durable(store.data_dir / relative, data)
    return relative.as_posix()


def expiry(retention_days: float, now: datetime | None = None) -> datetime:
    return (now or datetime.now(timezone.utc)) + timedelta(days=retention_days)


def purge_expired_photos(store: Store, now: datetime | None = None, batch: int = PURGE_BATCH) -> int:
    """Forget and remove up to `batch` query photos whose retention ended (and their rows' match
    lists); a file still named by a row that is kept longer (the same photo sent again) stays.
    Returns the rows cleared."""
    now = now or datetime.now(timezone.utc)
    with store.session() as session:
        rows = session.scalars(select(IdentificationLog).where(IdentificationLog.photo_expires_at <= now)
                               .order_by(IdentificationLog.photo_expires_at).limit(batch)).all()
        paths = {row.photo_path for row in rows if row.photo_path}
        for row in rows:  # the match lists go with the photo: they only serve its drawings
            row.photo_path = None
            row.photo_expires_at = None
            row.result = {**row.result, "candidates": [{k: v for k, v in c.items() if k != "matches"}
                                                       for c in row.result.get("candidates", [])]}
    for path in paths:
        with store.sessionmaker() as session:
            still_used = session.scalars(select(IdentificationLog.id).where(IdentificationLog.photo_path == path)
                                         .limit(1)).first()
        if still_used is None:
            (store.data_dir / path).unlink(missing_ok=True)
    return len(rows)


def identification_matches_png(store: Store, row: IdentificationLog, image_id: int, enrolled_photo: Path,
                               max_side: int = 800) -> bytes:
    """The kept query photo beside the enrolled photo `image_id` (one of the identification's
    candidates) with the verified matches drawn. UnknownImage when `image_id` is not a candidate;
    MissingSignature when the query photo is no longer kept."""
    candidates = [c for c in row.result.get("candidates", []) if c.get("image_id") == image_id]
    if not candidates:
        raise UnknownImage(f"image {image_id} is not a candidate of identification {row.id}")
    if not row.photo_path or not (store.data_dir / row.photo_path).is_file():
        raise MissingSignature(f"the query photo of identification {row.id} is not kept")
    matches = np.asarray(candidates[0].get("matches", []), np.float64).reshape(-1, 4)
    return draw_matches(read_image(store.data_dir / row.photo_path), read_image(enrolled_photo), matches,
                        max_side=max_side)


@dataclass(frozen=True)
class Sighting:
    """One logged identification in which a tree reached the threshold."""

    identification_id: int
    time: datetime
    score: float
    answer: bool  # the identification named this tree (not novel, not ambiguous, ranked first)
    ambiguous: bool
    photo_kept: bool
    image_id: int  # the tree's enrolled photo that matched best (its match drawing)


def sighting_in(row: IdentificationLog, tree_id: int) -> Sighting | None:
    """The sighting of `tree_id` in one logged identification, or None when the tree is not among
    its candidates at or above the threshold."""
    result = row.result or {}
    threshold = result.get("threshold", 0)
    candidates = result.get("candidates") or []
    mine = next((c for c in candidates if c.get("tree_id") == tree_id), None)
    if mine is None or mine.get("score", 0) < threshold:
        return None
    answer = not result.get("novel") and not result.get("ambiguous") and candidates[0] is mine
    return Sighting(row.id, row.time, float(mine["score"]), bool(answer), bool(result.get("ambiguous")),
                    row.photo_path is not None, int(mine.get("image_id", 0)))


def sighted_trees(result: dict | None) -> dict[int, float]:
    """tree id -> score of each candidate of a logged result at or above its threshold (the rows of
    `identification_candidates` written with the log row)."""
    result = result or {}
    threshold = result.get("threshold", 0) or 0
    found: dict[int, float] = {}
    for candidate in result.get("candidates") or []:
        tree_id, score = candidate.get("tree_id"), candidate.get("score", 0)
        if isinstance(tree_id, int) and isinstance(score, (int, float)) and score >= threshold:
            found.setdefault(tree_id, float(score))
    return found


def log_candidates(session: Session, row: IdentificationLog) -> None:
    """Write the sightings of a flushed log row (in its transaction)."""
    session.add_all([IdentificationCandidate(identification_id=row.id, tree_id=tree_id, key_id=row.key_id,
                                             score=score) for tree_id, score in sighted_trees(row.result).items()])


def sightings_of(session: Session, tree_id: int, key_id: int | None, before_id: int | None,
                 limit: int) -> tuple[list[Sighting], int | None]:
    """Sightings of `tree_id`, newest first, in identifications older than `before_id` (None: from
    the newest), asked for by `key_id` (None: by any key): found by the index on
    `identification_candidates`, then only their `limit` log rows read. Returns them and the id to
    go on before (None when there are no more)."""
    query = select(IdentificationCandidate.identification_id).where(IdentificationCandidate.tree_id == tree_id)
    if key_id is not None:
        query = query.where(IdentificationCandidate.key_id == key_id)
    if before_id is not None:
        query = query.where(IdentificationCandidate.identification_id < before_id)
    ids = list(session.scalars(query.order_by(IdentificationCandidate.identification_id.desc()).limit(limit + 1)))
    page = ids[:limit]
    rows = session.scalars(select(IdentificationLog).where(IdentificationLog.id.in_(page))
                           .order_by(IdentificationLog.id.desc())).all() if page else []
    found = [s for s in (sighting_in(row, tree_id) for row in rows) if s is not None]
    return found, (page[-1] if len(ids) > limit else None)


def log_identification(store: Store, result: IdentifyResult, photos: Sequence[QueryPhoto], key_id: int | None,
                       request_id: str | None, keep_photo_days: float) -> None:
    """Write the identification log row and its sightings (an identification is answered only
    once it is logged: 507 on a full disk). The photo kept is the one the best tree was found on;
    candidates found on another photo of the request are logged without their matches."""
    shown = result.best.query_photo if result.best is not None else 0
    kept_bytes = photos[shown].image_bytes
    keep = keep_photo_days > 0 and kept_bytes is not None
    with storage_full_guard("the identification log"):
        photo_path = keep_query_photo(store, bytes(kept_bytes), photos[shown].name) if keep else None
        with store.session() as session:
            logged = result.to_dict(include_matches=False)
            if keep:  # rows (x_query, y_query, x_enrolled, y_enrolled), for drawing them later
                for out, candidate in zip(logged["candidates"], result.candidates):
                    rows = candidate.matches if candidate.query_photo == shown else np.zeros((0, 4))
                    out["matches"] = np.round(np.asarray(rows, np.float64), 2).tolist()
            if request_id is not None:
                logged["request_id"] = request_id
            row = IdentificationLog(key_id=key_id, result=logged, novel=result.novel,
                                    latency_ms=result.timings_ms["total"], photo_path=photo_path,
                                    photo_expires_at=expiry(keep_photo_days) if keep else None)
            session.add(row)
            session.flush()
            log_candidates(session, row)
            result.identification_id = row.id
    purge_expired_photos(store)
