"""Rows the store tests build on."""

from __future__ import annotations

from sqlalchemy.orm import Session

from indexer.store.schema import Surface, Tree


def add_tree_surface(session: Session, external_ref: str, label: str, **tree_fields) -> tuple[Tree, Surface]:
    """One tree with one surface, flushed so that both have ids."""
    tree = Tree(external_ref=external_ref, **tree_fields)
    session.add(tree)
    session.flush()
    surface = Surface(tree_id=tree.id, label=label)
    session.add(surface)
    session.flush()
    return tree, surface
