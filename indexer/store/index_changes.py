"""The index change log: which photos each generation of the enrolled set added or removed.

Every commit that changes the enrolled set bumps ``index_generation`` and, in the same
transaction, writes its rows here (`record_changes`); writers queue on the generation row, so once
generation G is visible every row up to G is too. A process whose index is at generation g reads
the rows of g+1 … G (`changes_since`) and applies their net effect: its work is in proportion to
the change, not to the registry. When a generation in between has no row (pruned, or written
before the log existed) or says ``all``, it answers None and the caller rebuilds from the database.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sqlalchemy import delete, insert, select
from sqlalchemy.orm import Session

from indexer.store.schema import IndexChangeRecord, Setting

if TYPE_CHECKING:  # database.py imports this module (its bump writes the rows)
    from indexer.store.database import Store

GENERATION_KEY = "index_generation"  # the settings row (`database.SETTING_INDEX_GENERATION`)

# Generations of changes kept: a process further behind than this rebuilds instead.
KEEP_GENERATIONS = 100_000
PRUNE_EVERY = 1_000  # the writer of every PRUNE_EVERY-th generation prunes


@dataclass(frozen=True)
class IndexChanges:
    """The net change from one generation to `generation`: image ids added and removed."""

    generation: int
    added: list[int]
    removed: list[int]


def record_changes(session: Session, generation: int, added: Iterable[int] = (),
                   removed: Iterable[int] = ()) -> None:
    """Write generation `generation`'s rows (in the bump's transaction); neither added nor removed:
    one ``all`` row (a change a catching-up process must rebuild for)."""
    rows = ([{"generation": generation, "image_id": int(i), "change": "add"} for i in added]
            + [{"generation": generation, "image_id": int(i), "change": "remove"} for i in removed])
    session.execute(insert(IndexChangeRecord), rows or [{"generation": generation, "image_id": None,
                                                          "change": "all"}])
    if generation % PRUNE_EVERY == 0:
        session.execute(delete(IndexChangeRecord).where(IndexChangeRecord.generation <= generation - KEEP_GENERATIONS))


def changes_since(store: Store, generation: int) -> IndexChanges | None:
    """The net change from `generation` to the database's, or None when the log cannot say it
    (a generation missing or ``all``, or the database behind `generation`)."""
    with store.sessionmaker() as session:
        current = int(session.scalar(select(Setting.value).where(Setting.key == GENERATION_KEY)) or 0)
        if current < generation:
            return None
        rows = session.execute(select(IndexChangeRecord.generation, IndexChangeRecord.image_id, IndexChangeRecord.change)
                               .where(IndexChangeRecord.generation > generation,
                                      IndexChangeRecord.generation <= current)
                               .order_by(IndexChangeRecord.id)).all()
    if {g for g, _, _ in rows} != set(range(generation + 1, current + 1)):
        return None
    last: dict[int, str] = {}
    for _, image_id, change in rows:
        if change == "all":
            return None
        last[int(image_id)] = change
    return IndexChanges(current, sorted(i for i, c in last.items() if c == "add"),
                        sorted(i for i, c in last.items() if c == "remove"))
