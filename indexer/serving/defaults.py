"""The service's defaults: candidate budget, answer size, search radius, query working size, GV α/ρ,
novel threshold.

Every default the service, the `barkid index` / `calibrate` steps and the app settings share is
defined here once, with the evidence it was chosen on.
"""

from __future__ import annotations

DEFAULT_CANDIDATES = 200  # pre-filter candidates handed to geometric verification
# Which photos GV sees: descriptor votes ("votes") or the bag of words ("bow"); the bag of words
# ranks by light among thousands of look-alike photos (source: docs/decisions/registry-prefilter.md).
PREFILTER = "votes"
# A vote index file that wants a rebuild is built before the first answer ("blocking": the
# library's default, so benchmarks and evaluations measure the built index) or on a thread while
# the service answers ("background": what `barkid serve` does, `VOTES_REBUILD_SERVED`; source:
# docs/decisions/registry-prefilter.md).
VOTES_REBUILD = "blocking"
VOTES_REBUILD_SERVED = "background"
DEFAULT_TOP_K = 5  # trees in an answer
DEFAULT_RADIUS_KM = 5.0  # with lat/lon, trees farther than this are not searched

# A surface scores the mean GV score of its best SURFACE_PHOTOS photos, a tree its best surface;
# the COMPLETED_SURFACES best surfaces verified on fewer photos get up to COMPLETION_PHOTOS more
# of their enrolled photos verified first (source: docs/decisions/surface-score.md).
SURFACE_PHOTOS = 2
COMPLETED_SURFACES = 10
COMPLETION_PHOTOS = 3

# The working size of a query photo: its longest side, in pixels, when the detector runs on it
# (never more than the signature's own `max_side`, 1,600 px, at which photos are enrolled). A
# 12 MP phone photo detected at 1,280 px costs about 0.6 of the SIFT time at 1,600 px
# (source: docs/decisions/query-working-size.md).
QUERY_MAX_SIDE = 1280

# Threads GV's candidate groups run on within one query, each GEMM on the query's one BLAS thread
# (source: docs/decisions/blas-threads.md).
GV_THREADS = 2

# The thesis's GV (§3.1): α = 15 neighbours, ρ = 0.33, "not adjusted". A stored calibration that
# does not record its GV settings was made with these.
THESIS_GV_ALPHA = 15
THESIS_GV_RHO = 0.33

# The service's GV: a match needs ⌈ρα⌉ = 2 of its 10 spatial neighbours matched into its partner's
# neighbourhood. Two photos of a surface share only ≈ 1/3 of their keypoints, so the thesis's 5 of
# 15 drops most true matches (source: docs/decisions/service-gv.md).
GV_ALPHA = 10
GV_RHO = 0.2

# The threshold until `barkid calibrate` stores one: a GV score between what a photo reaches
# against other surfaces and against its own, after the similarity check (source:
# docs/decisions/default-threshold.md, docs/decisions/similarity-check.md).
DEFAULT_THRESHOLD = 24.0

# After GV, one similarity transform of the query onto each candidate photo is fitted to GV's
# matches (RANSAC), and a photo scores every mutual match (of either descriptor, fused) that it
# maps to within this fraction of the candidate's keypoint extent (≈ 16 px on a 600 px crop).
# Chance matches rarely fit one transform; true matches GV dropped under a light change are
# counted again (source: docs/decisions/similarity-check.md). None: GV's count alone.
GV_SIMILARITY_TOLERANCE = 0.027

# A fusion's companion per query: it describes the query's strongest COMPANION_KEYPOINTS keypoints
# (None: all), its GV verifies the COMPANION_SHORTLIST candidates SIFT's GV verified best (None:
# every candidate), on a thread of its own beside SIFT's search when COMPANION_THREAD (source:
# docs/decisions/companion-cost.md).
COMPANION_KEYPOINTS: int | None = 150
COMPANION_SHORTLIST: int | None = 10
COMPANION_THREAD = True
