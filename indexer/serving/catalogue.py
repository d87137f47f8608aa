"""Trees and surfaces: created on demand (bulk enrollment, `barkid index enroll`) or by the API,
with the location and label rules they must meet."""

from __future__ import annotations

import math
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from indexer.serving.errors import AlreadyExists, IdentifyError
from indexer.store.database import Store
from indexer.store.schema import Surface, Tree


def validate_location(latitude: float | None, longitude: float | None) -> None:
    """Raise IdentifyError unless both are None or a valid (lat, lon) in degrees."""
    if (latitude is None) != (longitude is None):
        raise IdentifyError("give both lat and lon, or neither")
    if latitude is not None and longitude is not None:
        if not (-90.0 <= latitude <= 90.0) or not (-180.0 <= longitude <= 180.0) \
                or not (math.isfinite(latitude) and math.isfinite(longitude)):
            raise IdentifyError(f"invalid location lat={latitude}, lon={longitude}")


def get_or_create_tree(session: Session, external_ref: str, *, species: str | None = None,
                       latitude: float | None = None, longitude: float | None = None,
                       metadata: dict[str, Any] | None = None) -> Tree:
    """The tree with `external_ref`, created with the given fields when absent."""
    tree = session.scalars(select(Tree).where(Tree.external_ref == external_ref)).first()
    if tree is None:
        validate_location(latitude, longitude)
        tree = Tree(external_ref=external_ref, species=species, latitude=latitude,
                    longitude=longitude, metadata_=metadata or {})
        session.add(tree)
        session.flush()
    return tree


def get_or_create_surface(session: Session, tree: Tree, label: str) -> Surface:
    """The surface of `tree` with `label`, created when absent."""
    surface = session.scalars(
        select(Surface).where(Surface.tree_id == tree.id, Surface.label == label)).first()
    if surface is None:
        surface = Surface(tree_id=tree.id, label=label)
        session.add(surface)
        session.flush()
    return surface


def create_tree(store: Store, external_ref: str, *, species: str | None, latitude: float | None,
                longitude: float | None, metadata: dict[str, Any]) -> Tree:
    """A new tree, committed; AlreadyExists when `external_ref` is taken (also by a concurrent
    request), IdentifyError for a bad location."""
    validate_location(latitude, longitude)
    taken = AlreadyExists(f"a tree with external_ref {external_ref!r} already exists")
    try:
        with store.session() as session:
            if session.scalars(select(Tree.id).where(Tree.external_ref == external_ref)).first() is not None:
                raise taken
            tree = Tree(external_ref=external_ref, species=species, latitude=latitude,
                        longitude=longitude, metadata_=metadata)
            session.add(tree)
            session.flush()
    except IntegrityError:
        raise taken from None
    return tree


def new_surface_label(tree: Tree, label: str | None, taken: set[str]) -> str:
    """The label of a new surface of `tree`: `label` (AlreadyExists when one of `taken`), else the
    next free Bark-Id frame name ``<external_ref>_frame-<n>``, n from the number of surfaces + 1."""
    if label is not None:
        if label in taken:
            raise AlreadyExists(f"tree {tree.id} already has a surface labelled {label!r}")
        return label
    number = len(taken) + 1
    while f"{tree.external_ref}_frame-{number}" in taken:
        number += 1
    return f"{tree.external_ref}_frame-{number}"


def create_surface(store: Store, tree_id: int, label: str) -> Surface:
    """A new surface of tree `tree_id`, committed (no photos yet)."""
    with store.session() as session:
        surface = Surface(tree_id=tree_id, label=label)
        session.add(surface)
        session.flush()
    return surface
