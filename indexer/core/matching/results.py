"""What matching returns: `MatchSet`, the matches of two photos as (M, 2) index pairs, and
`MatchTable`, one pair's descriptor nearest neighbours from one GEMM."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class MatchSet:
    """Matches between a query and a database image.

    pairs (M, 2) int32: [query keypoint index, database keypoint index], sorted by query index.
    score: the number of matches (the thesis's score g for LR and GV).
    """

    pairs: np.ndarray
    score: int = field(default=-1)

    def __post_init__(self) -> None:
        pairs = np.asarray(self.pairs)
        if pairs.size == 0:
            pairs = np.zeros((0, 2), np.int32)
        if pairs.ndim != 2 or pairs.shape[1] != 2:
            raise ValueError(f"MatchSet pairs must be (M, 2); got shape {pairs.shape}")
        if not np.issubdtype(pairs.dtype, np.integer):
            raise ValueError(f"MatchSet pairs must be integers; got {pairs.dtype}")
        if len(pairs) and pairs.min() < 0:
            raise ValueError("MatchSet pairs must be non-negative indices")
        pairs = np.ascontiguousarray(pairs, dtype=np.int32)
        pairs.setflags(write=False)
        object.__setattr__(self, "pairs", pairs)
        if self.score == -1:
            object.__setattr__(self, "score", len(pairs))
        elif int(self.score) != len(pairs):
            raise ValueError(f"MatchSet score {self.score} differs from its {len(pairs)} pairs")
        object.__setattr__(self, "score", int(self.score))

    @classmethod
    def empty(cls) -> MatchSet:
        return cls(np.zeros((0, 2), np.int32))

    def __len__(self) -> int:
        return self.score

    @property
    def query_indices(self) -> np.ndarray:
        """(M,) int32 query keypoint indices."""
        return self.pairs[:, 0]

    @property
    def database_indices(self) -> np.ndarray:
        """(M,) int32 database keypoint indices."""
        return self.pairs[:, 1]

    def to_lists(self) -> list[list[int]]:
        """Pairs as plain [[query, database], ...] for JSON."""
        return self.pairs.tolist()

    def to_json(self) -> dict:
        return {"pairs": self.to_lists(), "score": self.score}

    @classmethod
    def from_json(cls, data: dict) -> MatchSet:
        pairs = np.asarray(data.get("pairs", []), dtype=np.int64).reshape(-1, 2)
        return cls(pairs, int(data.get("score", len(pairs))))


@dataclass(frozen=True)
class MatchTable:
    """Descriptor nearest neighbours between one query and one database image (one GEMM).

    index (Nq, 2) int32: nearest and second-nearest database descriptor (-1 where absent).
    dist2 (Nq, 2) float32: their squared l2 distances (inf where absent).
    reverse (Ndb,) int32: for a database descriptor j, the query descriptor i with which it is a
    *mutual* nearest pair (d[i, j] the minimum of its row and of its column; one i per j, the
    lowest), -1 where j has none. That is all the mutual check reads, and is cheaper than a full
    reverse search (a column min instead of a column argmin).
    """

    index: np.ndarray
    dist2: np.ndarray
    reverse: np.ndarray

    @property
    def n_query(self) -> int:
        return len(self.index)

    @property
    def n_database(self) -> int:
        return len(self.reverse)

    def mutual(self) -> np.ndarray:
        """(Nq,) bool: query descriptor and its nearest database descriptor choose each other."""
        nearest = self.index[:, 0]
        ok = nearest >= 0
        out = np.zeros(self.n_query, bool)
        out[ok] = self.reverse[nearest[ok]] == np.flatnonzero(ok)
        return out
