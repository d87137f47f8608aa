"""Read-only lookups of the catalogue (trees, surfaces, images, signatures) that the API shows."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from indexer.serving.geo import haversine_km, near_box
from indexer.store.schema import ImageRecord, SignatureRecord, Surface, Tree


def find_tree(session: Session, tree_id: int) -> Tree | None:
    return session.get(Tree, tree_id)


def find_surface(session: Session, surface_id: int) -> Surface | None:
    return session.get(Surface, surface_id)


def find_image(session: Session, image_id: int) -> ImageRecord | None:
    return session.get(ImageRecord, image_id)


@dataclass(frozen=True)
class TreeFilter:
    """Which trees a listing shows: `external_ref` (one tree), `species` (exact), `near` (lat, lon,
    km: located trees within km of (lat, lon)), `updated_since` (an aware datetime: trees whose
    fields changed then or later)."""

    external_ref: str | None = None
    species: str | None = None
    near: tuple[float, float, float] | None = None
    updated_since: datetime | None = None


def list_trees(session: Session, filters: TreeFilter, *, after_id: int = 0, offset: int = 0,
               limit: int) -> tuple[int, list[Tree], bool]:
    """(how many trees match, the page of them by id after `after_id` and `offset`, whether more
    follow). `near` is a bounding box in SQL, then the exact haversine distance."""
    query = select(Tree.id)
    if filters.external_ref is not None:
        query = query.where(Tree.external_ref == filters.external_ref)
    if filters.species is not None:
        query = query.where(Tree.species == filters.species)
    if filters.updated_since is not None:
        query = query.where(Tree.updated_at >= filters.updated_since.astimezone(UTC))
    if filters.near is not None:
        lat, lon, km = filters.near
        rows = session.execute(query.add_columns(Tree.latitude, Tree.longitude).where(
            Tree.latitude.is_not(None), Tree.longitude.is_not(None), near_box(lat, lon, km)).order_by(Tree.id)).all()
        within = haversine_km(lat, lon, np.array([r[1] for r in rows]), np.array([r[2] for r in rows])) <= km \
            if rows else np.zeros(0, bool)
        ids = [int(r[0]) for r, keep in zip(rows, within, strict=True) if keep]
        total = len(ids)
        page = [i for i in ids if i > after_id][offset:offset + limit + 1]
    else:
        total = int(session.scalar(select(func.count()).select_from(query.subquery())) or 0)
        page = [int(i) for i in session.scalars(query.where(Tree.id > after_id).order_by(Tree.id)
                                                .offset(offset).limit(limit + 1)).all()]
    more = len(page) > limit
    page = page[:limit]
    trees = list(session.scalars(select(Tree).where(Tree.id.in_(page)).order_by(Tree.id)).all()) if page else []
    return total, trees, more


def surfaces_of(session: Session, tree_id: int) -> list[Surface]:
    """The surfaces of a tree, oldest first."""
    return list(session.scalars(select(Surface).where(Surface.tree_id == tree_id).order_by(Surface.id)).all())


def images_of(session: Session, surface_id: int) -> list[ImageRecord]:
    """The photos of a surface, oldest first."""
    return list(session.scalars(
        select(ImageRecord).where(ImageRecord.surface_id == surface_id).order_by(ImageRecord.id)).all())


def images_page(session: Session, surface_id: int, *, after_id: int, limit: int) -> tuple[list[ImageRecord], bool]:
    """A page of a surface's photos by id after `after_id`, and whether more follow."""
    rows = list(session.scalars(select(ImageRecord).where(ImageRecord.surface_id == surface_id,
                                                          ImageRecord.id > after_id)
                                .order_by(ImageRecord.id).limit(limit + 1)).all())
    return rows[:limit], len(rows) > limit


def images_by_id(session: Session, image_ids: list[int]) -> list[ImageRecord]:
    """The images with these ids, by id."""
    return list(session.scalars(
        select(ImageRecord).where(ImageRecord.id.in_(image_ids)).order_by(ImageRecord.id)).all())


def image_signatures(session: Session, image_id: int) -> list[tuple[str, str, int]]:
    """(descriptor model, vocabulary version, keypoints) of each signature of an image."""
    rows = session.execute(
        select(SignatureRecord.descriptor_model, SignatureRecord.vocabulary_version, SignatureRecord.n).where(
            SignatureRecord.image_id == image_id)).all()
    return [(str(m), str(v), int(n)) for m, v, n in rows]


def surface_counts(session: Session, surface_ids: list[int]) -> dict[int, int]:
    """surface id -> number of images."""
    if not surface_ids:
        return {}
    rows = session.execute(
        select(ImageRecord.surface_id, func.count())
        .where(ImageRecord.surface_id.in_(surface_ids))
        .group_by(ImageRecord.surface_id)
    ).all()
    return {int(s): int(n) for s, n in rows}


def tree_counts(session: Session, tree_ids: list[int]) -> dict[int, tuple[int, int]]:
    """tree id -> (surfaces, images)."""
    if not tree_ids:
        return {}
    surfaces = dict(session.execute(
        select(Surface.tree_id, func.count()).where(Surface.tree_id.in_(tree_ids)).group_by(Surface.tree_id)
    ).all())
    images = dict(session.execute(
        select(Surface.tree_id, func.count(ImageRecord.id))
        .join(ImageRecord, ImageRecord.surface_id == Surface.id)
        .where(Surface.tree_id.in_(tree_ids))
        .group_by(Surface.tree_id)
    ).all())
    return {t: (int(surfaces.get(t, 0)), int(images.get(t, 0))) for t in tree_ids}
