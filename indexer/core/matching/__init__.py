"""Scoring two signatures (thesis §2.9): BoW distance, Lowe ratio (LR) and geometric
verification (GV). Used alike by the service, the indexer and the evaluation; one concept a module, every public
name importable from `indexer.core.matching`.

Everything is vectorised over matches (numpy). Descriptor nearest neighbours come from one
float32 GEMM per image pair (the database side augmented with |db_j|², so the GEMM gives squared
l2 distances up to a row constant), a row ``argmin`` and a column ``min`` (for the mutual check).
For 500 × 500 × 128 on the 2-core dev VM, single thread, this measured ≈ 0.9 ms of CPU against
≈ 2.2 ms for ``faiss.knn`` / ``IndexFlatL2`` with k=2 (≈ 4.2 ms with the reverse search the
mutual check needs), so numpy is used (benchmarks/matching.py prints the comparison).

Conventions
-----------
- Distances are squared l2 (``dist2``) throughout; ties go to the lowest index (``argmin``).
- Lowe ratio: Lowe (2004) and OpenCV's usual ``m.distance < 0.8 * n.distance`` compare plain
  (not squared) l2 distances; the thesis uses ratio 0.8 without saying more, so the test is
  ``d1 / d2 < ratio`` on plain distances, computed as ``d1² < ratio² · d2²``.
- GV (figure 2.8): the putative set M gives each query descriptor its nearest database descriptor.
  A match (i, j) ∈ M is accepted when at least ``ceil(rho * alpha)`` (5 for 0.33 · 15) of the
  ``alpha`` spatial nearest neighbours of keypoint i in the query image are matched, in M, to one
  of the ``alpha`` spatial nearest neighbours of keypoint j in the database image. Neighbours
  exclude the keypoint itself and use (x, y) only.
- ``one_to_one=True`` (default, our deviation from the thesis): M keeps only *mutual* nearest
  neighbours. The thesis's many-to-one M lets a database photo with few keypoints absorb every
  query descriptor: with 25 keypoints, the 15 spatial neighbours of any of them are 60 % of that
  image, so random matches pass the ρ test and the photo scores ≈ |V_q| against every query
  (measured: P@1 from 1.00 to 0.05 on 20 surfaces). With mutual matches such a photo can score at
  most its own keypoint count. ``one_to_one=False`` reproduces the thesis.
- Images with ≤ alpha keypoints: neighbour lists are truncated to the keypoints that exist, but
  the acceptance count stays ``ceil(rho * alpha)``, so a small image is never made easier to
  match; an image with ≤ ``ceil(rho * alpha)`` keypoints cannot have an accepted match.
- Lowe ratio with fewer than 2 database descriptors is undefined (no second neighbour): no match.
"""

from indexer.core.matching.batched_gv import batched_geometric_verification
from indexer.core.matching.bow import bow_distance
from indexer.core.matching.gv import geometric_verification, verify_match_union
from indexer.core.matching.lowe_ratio import lowe_ratio
from indexer.core.matching.nearest import match_table, nearest_neighbours, putative_matches
from indexer.core.matching.pairs import unique_pairs
from indexer.core.matching.results import MatchSet, MatchTable
from indexer.core.matching.similarity import (
    SIMILARITY_CONFIDENCE,
    SIMILARITY_ITERATIONS,
    keypoint_extent,
    similarity_check,
)
from indexer.core.matching.spatial import spatial_neighbours

__all__ = [
    "SIMILARITY_CONFIDENCE", "SIMILARITY_ITERATIONS", "MatchSet", "MatchTable", "batched_geometric_verification",
    "bow_distance", "geometric_verification", "keypoint_extent", "lowe_ratio", "match_table", "nearest_neighbours",
    "putative_matches", "similarity_check", "spatial_neighbours", "unique_pairs", "verify_match_union",
]
