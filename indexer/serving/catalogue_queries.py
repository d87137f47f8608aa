"""Read-only lookups of the catalogue (trees, surfaces, images, signatures) that the API shows."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from indexer.store.schema import ImageRecord, SignatureRecord, Surface, Tree


def find_tree(session: Session, tree_id: int) -> Tree | None:
    return session.get(Tree, tree_id)


def find_surface(session: Session, surface_id: int) -> Surface | None:
    return session.get(Surface, surface_id)


def find_image(session: Session, image_id: int) -> ImageRecord | None:
    return session.get(ImageRecord, image_id)


def list_trees(session: Session, *, external_ref: str | None, offset: int, limit: int) -> tuple[int, list[Tree]]:
    """(how many trees match, the page of them oldest first); `external_ref` picks one tree."""
    query = select(Tree)
    if external_ref is not None:
        query = query.where(Tree.external_ref == external_ref)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    trees = session.scalars(query.order_by(Tree.id).offset(offset).limit(limit)).all()
    return int(total), list(trees)


def surfaces_of(session: Session, tree_id: int) -> list[Surface]:
    """The surfaces of a tree, oldest first."""
    return list(session.scalars(select(Surface).where(Surface.tree_id == tree_id).order_by(Surface.id)).all())


def surface_labels(session: Session, tree_id: int) -> set[str]:
    """The labels a tree's surfaces already use."""
    return set(session.scalars(select(Surface.label).where(Surface.tree_id == tree_id)).all())


def images_of(session: Session, surface_id: int) -> list[ImageRecord]:
    """The photos of a surface, oldest first."""
    return list(session.scalars(
        select(ImageRecord).where(ImageRecord.surface_id == surface_id).order_by(ImageRecord.id)).all())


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
