"""Lowe's ratio test (LR), the thesis's second scoring."""

from __future__ import annotations

import numpy as np

from indexer.core.matching.nearest import _table_for
from indexer.core.matching.results import MatchSet, MatchTable


def lowe_ratio(
    desc_q: np.ndarray,
    desc_db: np.ndarray,
    ratio: float = 0.8,
    *,
    one_to_one: bool = False,
    table: MatchTable | None = None,
) -> MatchSet:
    """Lowe ratio test: keep (i, nn1(i)) when d1 / d2 < ratio on plain l2 distances.

    desc_q (Nq, D), desc_db (Ndb, D). The thesis's LR is many-to-one (default);
    one_to_one=True additionally requires the match to be mutual. Fewer than 2 database
    descriptors: no second neighbour, so no match.
    """
    if not (0.0 < float(ratio) <= 1.0):
        raise ValueError(f"ratio must be in (0, 1]; got {ratio!r}")
    table = _table_for(desc_q, desc_db, table)
    if table.n_database < 2 or table.n_query == 0:
        return MatchSet.empty()
    d1, d2 = table.dist2[:, 0], table.dist2[:, 1]
    keep = (d1 < np.float32(float(ratio) ** 2) * d2) & (table.index[:, 1] >= 0)  # no 2nd neighbour: no test
    if one_to_one:
        keep &= table.mutual()
    qi = np.flatnonzero(keep).astype(np.int32)
    return MatchSet(np.stack([qi, table.index[qi, 0]], axis=1))
