"""The start-up sweep: what a crash (or an older version) can leave behind is removed before
the service takes requests, and each kind is counted in the log.

- surfaces without photos: a surface is created in the transaction of its first photo, so only a
  crash in an older version, or deleting a surface's last photo, leaves one; it is removed
  (its label is free again) unless a queued bulk job still means to enroll into it;
- photo files no image row references (a crash between a delete's commit and its unlink, or
  between a photo's write and its commit) once older than the grace age (`orphan_grace_s`: a
  younger one may be another process's photo not yet committed), and stray temporary files of
  interrupted durable writes;
- permissions wider than the owner's: the data dir becomes 0700, the SQLite files and the index
  files 0600.
"""

from __future__ import annotations

import logging

from sqlalchemy import delete, exists, select

from indexer.serving.enrollment_jobs import PENDING
from indexer.serving.photo_files import sweep_orphans
from indexer.store.database import Store
from indexer.store.schema import EnrollmentItem, ImageRecord, Surface

log = logging.getLogger("barkid.housekeeping")


def remove_empty_surfaces(store: Store) -> list[str]:
    """Delete the surfaces that have no photo and no pending bulk item; returns their labels."""
    with store.session() as session:
        empty = select(Surface.id, Surface.label).where(
            ~exists().where(ImageRecord.surface_id == Surface.id),
            ~exists().where(EnrollmentItem.surface_id == Surface.id, EnrollmentItem.status.in_(PENDING)))
        rows = session.execute(empty).all()
        if rows:
            session.execute(delete(Surface).where(Surface.id.in_([r[0] for r in rows])))
    return [r[1] for r in rows]


def sweep(store: Store, *, grace_s: float) -> dict[str, int]:
    """Run every start-up clean-up (`grace_s`: the age an orphan photo file must reach before it
    is removed); returns the counts (all logged)."""
    counts = {"permissions_fixed": len(store.restrict_permissions())}
    labels = remove_empty_surfaces(store)
    counts["empty_surfaces"] = len(labels)
    counts.update(sweep_orphans(store, grace_s=grace_s))
    if labels:
        log.warning("removed %d surfaces without photos: %s", len(labels), ", ".join(labels[:20]))
    log.info("start-up sweep: %s", ", ".join(f"{k} {v}" for k, v in counts.items()))
    return counts
