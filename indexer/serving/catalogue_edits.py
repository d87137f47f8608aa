"""Trees and surfaces: created on demand (bulk enrollment, `barkid index enroll`) or by the API,
with the location and label rules they must meet."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from indexer.serving.errors import AlreadyExists, InvalidRequest, UnknownTree, VersionMismatch
from indexer.store.database import Store
from indexer.store.schema import Surface, Tree, utcnow


def validate_location(latitude: float | None, longitude: float | None) -> None:
    """Raise InvalidRequest unless both are None or a valid (lat, lon) in degrees."""
    if (latitude is None) != (longitude is None):
        raise InvalidRequest("give both lat and lon, or neither")
    if latitude is not None and longitude is not None:
        if not (-90.0 <= latitude <= 90.0) or not (-180.0 <= longitude <= 180.0) \
                or not (math.isfinite(latitude) and math.isfinite(longitude)):
            raise InvalidRequest(f"invalid location lat={latitude}, lon={longitude}")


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
                longitude: float | None, metadata: dict[str, Any],
                on_commit: Callable[[Session, Tree], None] | None = None) -> Tree:
    """A new tree, committed (with what `on_commit(session, tree)` writes once it is flushed, in
    its transaction); AlreadyExists when `external_ref` is taken (also by a concurrent request),
    InvalidRequest for a bad location."""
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
            if on_commit is not None:
                on_commit(session, tree)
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


# The fields of a tree an edit may change (`update_tree`).
EDITABLE_TREE_FIELDS = ("external_ref", "species", "latitude", "longitude", "metadata")


def merge_patch(target: Any, patch: Any) -> Any:
    """`patch` applied to `target` as an RFC 7396 JSON merge patch (objects merged member by
    member, null removes a member, anything else replaces)."""
    if not isinstance(patch, dict):
        return patch
    result = dict(target) if isinstance(target, dict) else {}
    for name, value in patch.items():
        if value is None:
            result.pop(name, None)
        else:
            result[name] = merge_patch(result.get(name), value)
    return result


def update_tree(store: Store, tree_id: int, patch: dict[str, Any], *,
                if_version: Callable[[Tree], bool]) -> Tree:
    """Apply a merge patch of `EDITABLE_TREE_FIELDS` to tree `tree_id` and commit, with its
    `version` bumped and `updated_at` set, provided `if_version(tree)` holds for the tree as it is
    (the row is locked meanwhile). UnknownTree; VersionMismatch when `if_version` fails (nothing
    changed); AlreadyExists for a taken external_ref; InvalidRequest for a half or bad location.
    A patch that changes nothing changes neither the version nor `updated_at`."""
    unknown = set(patch) - set(EDITABLE_TREE_FIELDS)
    if unknown:
        raise InvalidRequest(f"fields that cannot be changed: {', '.join(sorted(unknown))}")
    try:
        with store.session() as session:
            tree = session.get(Tree, tree_id, with_for_update=True)
            if tree is None:
                raise UnknownTree(f"no tree {tree_id}")
            if not if_version(tree):
                raise VersionMismatch(int(tree.version))
            current = {"external_ref": tree.external_ref, "species": tree.species, "latitude": tree.latitude,
                       "longitude": tree.longitude, "metadata": tree.metadata_ or {}}
            merged = merge_patch(current, patch)  # a field set to null is removed: read back as None
            merged = {name: merged.get(name) for name in EDITABLE_TREE_FIELDS} | {
                "metadata": merged.get("metadata") or {}}
            if merged.get("external_ref") is None:
                raise InvalidRequest("external_ref cannot be removed")
            validate_location(merged.get("latitude"), merged.get("longitude"))
            if merged["external_ref"] != tree.external_ref and session.scalars(
                    select(Tree.id).where(Tree.external_ref == merged["external_ref"])).first() is not None:
                raise AlreadyExists(f"a tree with external_ref {merged['external_ref']!r} already exists")
            if merged != current:
                tree.external_ref, tree.species = merged["external_ref"], merged.get("species")
                tree.latitude, tree.longitude = merged.get("latitude"), merged.get("longitude")
                tree.metadata_ = merged["metadata"]
                tree.version = int(tree.version) + 1
                tree.updated_at = utcnow()
            session.flush()
    except IntegrityError:
        raise AlreadyExists(f"a tree with external_ref {patch.get('external_ref')!r} already exists") from None
    return tree
