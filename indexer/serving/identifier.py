"""The query path, and `Identifier`: the one object a service holds.

Identify (``Identifier.identify``): decode → signature (keypoints, descriptors, BoW) → the
pre-filter's top ``candidates`` (200) images (`prefilter`: descriptor votes by default, else the
FAISS BoW search), restricted to the images of trees within ``radius_km`` of (lat, lon) when
given (`geo`; trees without a location stay admissible) → geometric verification (GV, thesis §2.9, α and ρ in `defaults`) of each candidate
(with a companion descriptor, a fusion such as sift+deepbark: GV of each descriptor's matches,
the companion's on SIFT's best candidates only, `companion.CompanionPlan`; the image's score the sum of both counts; with votes, the larger of that and the photo's vote
check, `core.vote_check`) → the best surfaces verified on one photo get up to
three more of their enrolled photos verified → per surface, the mean score of its best two
photos, per tree its best surface (`ranking`) → the decision (`thresholds.decide`): the best
tree's score below the novel-surface threshold → novel; above it but less than the calibrated
tree margin ahead of the second-best other tree → ambiguous; else that tree. Every stage is timed (milliseconds).

Everything else `Identifier` offers delegates: enrollment (`enrollment`), deletion (`deletion`),
re-indexing (`reindex`), the index kept in step with the database (`index_sync`), the match
picture of two enrolled photos (`match_image`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import faiss
import numpy as np

from indexer.core.channels import needs_colour
from indexer.core.imageio import decode_image, photo_size
from indexer.core.matching import batched_geometric_verification, similarity_check, spatial_neighbours
from indexer.core.matching.similarity import CHECK_MODELS
from indexer.core.signatures import SIGNATURE_PRESETS, DescriptorBackend, Signature, SignatureConf, patch_mismatches
from indexer.core.vocabulary import Vocabulary
from indexer.core.vote_check import vote_check
from indexer.serving.backends import register_model, resolve_descriptors
from indexer.serving.blas import BlasLimit
from indexer.serving.candidates import CandidateSignature, load_candidates, other_photos
from indexer.serving.catalogue_edits import validate_location
from indexer.serving.companion import (
    COMPANION_PLAN,
    CompanionPlan,
    companion_gv,
    companion_status,
    resolved,
    shortlist,
    strongest,
)
from indexer.serving.defaults import (
    COMPLETED_SURFACES,
    COMPLETION_PHOTOS,
    DEFAULT_CANDIDATES,
    DEFAULT_RADIUS_KM,
    DEFAULT_TOP_K,
    GV_ALPHA,
    GV_RHO,
    GV_SIMILARITY_TOLERANCE,
    GV_THREADS,
    PREFILTER,
    QUERY_MAX_SIDE,
    VOTES_REBUILD,
)
from indexer.serving.deletion import delete_images, delete_surface, delete_tree
from indexer.serving.enrollment import InTransaction, PhotoToEnroll, SurfaceTarget, enroll_image, enroll_images
from indexer.serving.errors import InvalidRequest
from indexer.serving.geo import admissible_image_ids
from indexer.serving.index_sync import IndexSync
from indexer.serving.kept_identifications import log_identification
from indexer.serving.match_image import ImageMatches, enrolled_image_matches
from indexer.serving.photo_checks import PhotoLimits, check_photo, measure_photo
from indexer.serving.prefilter import PREFILTERS, VotePrefilter, prefilter_space, votes_file
from indexer.serving.query_photos import MAX_QUERY_PHOTOS, QueryPhoto, QuerySignature
from indexer.serving.query_scale import second_look
from indexer.serving.ranking import VerifiedPhoto, rank_trees, surfaces_to_complete
from indexer.serving.reindex import reindex
from indexer.serving.results import IdentifyResult, StageTimer
from indexer.serving.signature_maker import SignatureMaker
from indexer.serving.status import IdentifierStatus, calibration_status, catalogue_counts, images_without_signature
from indexer.serving.thresholds import DecisionSettings, ThresholdLookup, decide
from indexer.serving.vocabularies import load_signature_conf, load_vocabulary
from indexer.store.bow_index import DEFAULT_IVF_THRESHOLD, BowIndex, Consistency, ensure_consistent
from indexer.store.database import Store, votes_beside

log = logging.getLogger(__name__)


class Identifier:
    """Enrolls photos and identifies query photos against one database + BoW index.

    Thread-safe: writes (enrollment, deletion, index refresh) are serialised by the index's lock;
    identifications run concurrently with each other and only take that lock when the database
    generation moved (another process enrolled) and the index must be refreshed. `candidates`,
    `radius_km`, `gv_alpha`, `gv_rho` and `threshold_override` are read on every call.
    """

    def __init__(self, store: Store, backend: DescriptorBackend, signature_conf: SignatureConf,
                 vocabulary: Vocabulary, index: BowIndex, *, candidates: int = DEFAULT_CANDIDATES,
                 threshold: float | None = None, radius_km: float = DEFAULT_RADIUS_KM,
                 gv_alpha: int = GV_ALPHA, gv_rho: float = GV_RHO,
                 ivf_threshold: int = DEFAULT_IVF_THRESHOLD, blas_threads: int | None = 1,
                 query_max_side: int | None = QUERY_MAX_SIDE, gv_threads: int = GV_THREADS,
                 companion: DescriptorBackend | None = None,
                 similarity_tolerance: float | None = GV_SIMILARITY_TOLERANCE, prefilter: str = PREFILTER,
                 photo_limits: PhotoLimits | None = None, check_model: str = "similarity",
                 votes_path: Path | None = None, companion_plan: CompanionPlan = COMPANION_PLAN,
                 votes_rebuild: str = VOTES_REBUILD) -> None:
        if candidates < 1:
            raise ValueError(f"candidates must be >= 1, got {candidates}")
        if query_max_side is not None and (isinstance(query_max_side, bool) or int(query_max_side) != query_max_side
                                           or query_max_side < 64):
            raise ValueError(f"query_max_side must be an integer >= 64 or None, got {query_max_side!r}")
        self.store = store
        self.maker = SignatureMaker(backend, signature_conf, vocabulary, companion)
        self.sync = IndexSync(store, index, dim=vocabulary.k, descriptor_model=self.maker.descriptor_model,
                              vocabulary_version=self.maker.vocabulary_version, ivf_threshold=ivf_threshold)
        self.thresholds = ThresholdLookup(store)
        if prefilter not in PREFILTERS:
            raise ValueError(f"prefilter must be one of {', '.join(PREFILTERS)}, got {prefilter!r}")
        self.prefilter = prefilter
        space = prefilter_space(prefilter, self.maker.descriptor_model)
        self.votes = (None if space is None else
                      VotePrefilter(store, self.maker.descriptor_model, vocabulary.dim,
                                    votes_file(votes_path or store.votes_path, prefilter), space,
                                    also=(votes_path or store.votes_path,), rebuild=votes_rebuild))
        self.blas = BlasLimit(blas_threads)
        self.candidates = int(candidates)
        self.threshold_override = threshold
        self.radius_km = float(radius_km)
        self.gv_alpha = int(gv_alpha)
        self.gv_rho = float(gv_rho)
        if similarity_tolerance is not None and not (math.isfinite(similarity_tolerance) and similarity_tolerance > 0):
            raise ValueError(f"similarity_tolerance must be a number > 0 or None, got {similarity_tolerance!r}")
        self.similarity_tolerance = None if similarity_tolerance is None else float(similarity_tolerance)
        self.query_max_side = None if query_max_side is None else int(query_max_side)
        self._gv_executor: ThreadPoolExecutor | None = None
        self.gv_threads = gv_threads
        self.photo_limits = photo_limits  # None: query photos are searched unchecked
        if check_model not in CHECK_MODELS:
            raise ValueError(f"check_model must be one of {', '.join(CHECK_MODELS)}, got {check_model!r}")
        self.check_model = check_model  # the transform the similarity check fits
        self.query_rescale: tuple[float, ...] = ()  # `query_scale.parse_factors`; (): one pass only
        self.query_tilts: tuple[float, ...] = ()  # `query_scale.parse_tilts`: tilted views in that pass
        self.companion_plan = companion_plan  # what the companion does per query (`companion`)
        self._companion_executor = ThreadPoolExecutor(1, thread_name_prefix="companion")

    @classmethod
    def open(cls, store: Store, *, descriptor: str = "sift", precision: str = "int8",
             weights_dir: Path | None = None, index_path: Path | None = None,
             candidates: int = DEFAULT_CANDIDATES, threshold: float | None = None,
             radius_km: float = DEFAULT_RADIUS_KM, ivf_threshold: int = DEFAULT_IVF_THRESHOLD,
             backend: DescriptorBackend | None = None, signature_conf: SignatureConf | None = None,
             gv_alpha: int = GV_ALPHA, gv_rho: float = GV_RHO, faiss_threads: int | None = 1,
             blas_threads: int | None = 1, query_max_side: int | None = QUERY_MAX_SIDE,
             gv_threads: int = GV_THREADS, companion: DescriptorBackend | None = None,
             similarity_tolerance: float | None = GV_SIMILARITY_TOLERANCE, prefilter: str = PREFILTER,
             photo_limits: PhotoLimits | None = None, check_model: str = "similarity",
             companion_plan: CompanionPlan = COMPANION_PLAN, votes_rebuild: str = VOTES_REBUILD) -> Identifier:
        """The identifier of a service: backend, signature conf, active vocabulary, consistent index.

        The backend is `backend` (with `companion`, a learned descriptor of its keypoints, or
        None), else `descriptor` at `precision` (`resolve_descriptors`, where ``auto`` is the
        served default; a fusion such as "sift+deepbark" gives both). The signature conf is, in
        order: `signature_conf`, the one stored with the active vocabulary
        (`save_vocabulary(signature_conf=...)`), the backend's preset. Queries are detected at a working size of at most `query_max_side`
        pixels (None: the signature conf's), enrolled photos at the conf's. `prefilter` picks the
        candidates GV sees (`prefilter.PREFILTERS`: descriptor votes or the BoW search). GV's candidate
        groups run on `gv_threads` threads (one BLAS thread each); `similarity_tolerance`: the
        similarity check after GV (`matching.similarity_check`; None: GV's count alone); `photo_limits`:
        the checks a query photo passes before it is searched (`photo_checks.PHOTO_LIMITS`; None: none); `check_model`:
        the transform the similarity check fits (`matching.CHECK_MODELS`); `companion_plan`: what a
        fusion's companion describes and verifies per query (`companion.CompanionPlan`).

        Raises NotReady when the database has no vocabulary for the backend's model, and
        `signatures.BackendUnavailable` when a learned model's weights are missing.
        An `index_path` of its own puts the vote index beside it (``<name>.votes.faiss``); `votes_rebuild`: `VotePrefilter`'s.
        Runs `ensure_consistent` (the index is rebuilt from the database when needed); what it
        found is in `last_consistency`. `faiss_threads` caps FAISS's OpenMP threads here and in every
        query (`BlasLimit`; None: leave them): a one-query search gains nothing from them and, on a
        shared CPU, loses a lot (10k BoW search measured 72 ms with 2 threads vs 11 ms with 1 under load).
        """
        if faiss_threads is not None:
            faiss.omp_set_num_threads(int(faiss_threads))
        if backend is None:
            backend, companion = resolve_descriptors(descriptor, precision, weights_dir)
        conf = signature_conf if signature_conf is not None else load_signature_conf(store, backend.model_id)
        if conf is None:
            conf = SIGNATURE_PRESETS[backend.name]
        for described in (backend, companion):
            if described is None:
                continue
            for mismatch in patch_mismatches(replace(conf, descriptor=described.name), described):
                log.warning("%s: signature settings differ from the model's training: %s", described.model_id, mismatch)
            register_model(store, described)
        vocabulary = load_vocabulary(store, backend.model_id)
        path = Path(index_path) if index_path is not None else store.index_path
        index, consistency = ensure_consistent(
            store, vocabulary.k, path, descriptor_model=backend.model_id,
            vocabulary_version=vocabulary.version, ivf_threshold=ivf_threshold)
        identifier = cls(store, backend, conf, vocabulary, index, candidates=candidates,
                         threshold=threshold, radius_km=radius_km, ivf_threshold=ivf_threshold,
                         gv_alpha=gv_alpha, gv_rho=gv_rho, blas_threads=blas_threads,
                         query_max_side=query_max_side, gv_threads=gv_threads, companion=companion,
                         similarity_tolerance=similarity_tolerance, prefilter=prefilter,
                         photo_limits=photo_limits, check_model=check_model,
                         votes_path=None if index_path is None else votes_beside(path), companion_plan=companion_plan,
                         votes_rebuild=votes_rebuild)
        identifier.sync.last_consistency, identifier.blas.openmp_threads = consistency, faiss_threads
        return identifier

    @property
    def gv_threads(self) -> int:
        """Threads GV's candidate groups run on in one query (1: the query's own thread)."""
        return self._gv_thread_count

    @gv_threads.setter
    def gv_threads(self, threads: int) -> None:
        if isinstance(threads, bool) or int(threads) != threads or threads < 1:
            raise ValueError(f"gv_threads must be a positive integer, got {threads!r}")
        self._gv_thread_count = int(threads)
        old, self._gv_executor = self._gv_executor, (
            ThreadPoolExecutor(int(threads), thread_name_prefix="gv") if threads > 1 else None)
        if old is not None:
            old.shutdown(wait=True)

    # ---------------------------------------------------------------- what it serves
    @property
    def backend(self) -> DescriptorBackend:
        return self.maker.backend

    @property
    def signature_conf(self) -> SignatureConf:
        return self.maker.conf

    @property
    def query_conf(self) -> SignatureConf:
        """The conf queries are detected with: the signature conf at the query working size."""
        return self.maker.query_conf(self.query_max_side)

    @property
    def vocabulary(self) -> Vocabulary:
        return self.maker.vocabulary

    @property
    def companion(self) -> DescriptorBackend | None:
        return self.maker.companion

    @property
    def descriptor_model(self) -> str:
        """The backend's model id (the BoW and the index are its)."""
        return self.maker.descriptor_model

    @property
    def vote_space(self) -> str | None:
        """The space the vote pre-filter searches (`vote_index.vote_space`); None: the bag of words."""
        return None if self.votes is None else self.votes.space

    @property
    def scoring_model(self) -> str:
        """What a GV score counts the matches of (`SignatureMaker.scoring_model`)."""
        return self.maker.scoring_model

    @property
    def vocabulary_version(self) -> str:
        return self.maker.vocabulary_version

    @property
    def index(self) -> BowIndex:
        return self.sync.index

    @property
    def last_consistency(self) -> Consistency | None:
        return self.sync.last_consistency

    def current_threshold(self) -> tuple[float, str]:
        """(threshold, source): "setting", "calibrated" or "default" (`ThresholdLookup.current`)."""
        settings = self.decision_settings()
        return settings.threshold, settings.threshold_source

    def decision_settings(self) -> DecisionSettings:
        """Threshold and minimum tree margin with their sources (`ThresholdLookup.settings`)."""
        return self.thresholds.settings(override=self.threshold_override, gv_alpha=self.gv_alpha,
                                        gv_rho=self.gv_rho, descriptor_model=self.scoring_model,
                                        query_max_side=self.query_conf.max_side,
                                        signature_max_side=self.signature_conf.max_side,
                                        similarity_tolerance=self.similarity_tolerance, prefilter=self.prefilter,
                                        check_model=self.check_model, vote_space=self.vote_space,
                                        companion=None if self.maker.companion is None else self.companion_plan)

    # ---------------------------------------------------------------- index upkeep
    def ensure_consistent(self) -> Consistency:
        return self.sync.ensure_consistent()

    def catch_up(self) -> None:
        """Take other processes' writes into the index (by the change log where it can)."""
        self.sync.refresh_if_stale()

    @contextmanager
    def batch(self) -> Iterator[None]:
        """Index saves deferred to the end of the block (`IndexSync.batch`)."""
        with self.sync.batch():
            yield
        if self.votes is not None:
            self.votes.refresh()

    def flush(self) -> None:
        self.sync.flush()

    # ---------------------------------------------------------------- catalogue writes
    def enroll_image(self, surface_id: int, image_bytes: bytes, name: str = "upload", *,
                     image: np.ndarray | None = None, mask: np.ndarray | None = None,
                     enrollment_item_id: int | None = None, allow_duplicate: bool = True,
                     signatures: tuple[Signature, Signature | None] | None = None) -> int:
        """Enroll one photo on an existing surface; returns the new image id (`enrollment.enroll_image`)."""
        return enroll_image(self.sync, self.maker, surface_id, image_bytes, name, gv_alpha=self.gv_alpha,
                            image=image, mask=mask, enrollment_item_id=enrollment_item_id,
                            allow_duplicate=allow_duplicate, signatures=signatures)

    def enroll_images(self, surface_id: SurfaceTarget, photos: Sequence[PhotoToEnroll], *,
                      allow_duplicate: bool = True, with_commit: InTransaction | None = None) -> list[int]:
        """Enroll several photos in one transaction, all or none; their ids (`enrollment.enroll_images`)."""
        return enroll_images(self.sync, self.maker, surface_id, photos, gv_alpha=self.gv_alpha,
                             allow_duplicate=allow_duplicate, with_commit=with_commit)

    def delete_images(self, image_ids: Iterable[int]) -> int:
        return delete_images(self.sync, image_ids)

    def delete_surface(self, surface_id: int) -> int:
        return delete_surface(self.sync, surface_id)

    def delete_tree(self, tree_id: int) -> int:
        return delete_tree(self.sync, tree_id)

    def reindex(self, *, progress: bool = True, beside: bool = False, on_progress=None) -> dict[str, int]:
        """Every signature brought up to this model, vocabulary and GV α (`reindex.reindex`;
        `beside`: other models' rows kept)."""
        return reindex(self.sync, self.maker, gv_alpha=self.gv_alpha, progress=progress, beside=beside,
                       on_progress=on_progress)

    def image_matches(self, image_id: int, against: int) -> ImageMatches:
        """The verified matches between two enrolled photos, drawn (`match_image`)."""
        return enrolled_image_matches(self.store, image_id, against, descriptor_model=self.descriptor_model,
                                      gv_alpha=self.gv_alpha, gv_rho=self.gv_rho,
                                      similarity_tolerance=self.similarity_tolerance)

    # ---------------------------------------------------------------- identification
    def identify(self, image_bytes: bytes | None, *, top_k: int = DEFAULT_TOP_K,
                 lat: float | None = None, lon: float | None = None,
                 radius_km: float | None = None, image: np.ndarray | None = None,
                 mask: np.ndarray | None = None, key_id: int | None = None, log: bool = True,
                 name: str = "upload", request_id: str | None = None,
                 keep_photo_days: float = 0) -> IdentifyResult:
        """Identify one photo (see the module docstring for the stages; `identify_photos`)."""
        return self.identify_photos([QueryPhoto(image_bytes, image, mask, name)], top_k=top_k, lat=lat, lon=lon,
                                    radius_km=radius_km, key_id=key_id, log=log, request_id=request_id,
                                    keep_photo_days=keep_photo_days)

    def identify_photos(self, photos: Sequence[QueryPhoto], *, top_k: int = DEFAULT_TOP_K,
                        lat: float | None = None, lon: float | None = None, radius_km: float | None = None,
                        key_id: int | None = None, log: bool = True, request_id: str | None = None,
                        keep_photo_days: float = 0) -> IdentifyResult:
        """Identify 1–`MAX_QUERY_PHOTOS` photos of one surface as one answer (one decision on one
        score scale: each query photo is verified against the enrolled photos, and a surface scores
        the mean of its best two (query photo, enrolled photo) pairs, so one photo scores as ever).

        Each photo is checked (`photo_checks`, unless `photo_limits` is None) after its signature
        and before any search: an unusable one raises `UnusablePhoto`, nothing is searched or logged.
        lat/lon in degrees: only trees within `radius_km` (default: the identifier's) or without a
        location are searched. With `log`, the query is written to the identification log with
        `key_id` (and `request_id`, the HTTP request's id); with `keep_photo_days` > 0 the photo
        the best tree was found on and that tree's matches are kept that long (`identifications`),
        and the result's `identification_id` names the log row. Raises ImageError for bad bytes,
        InvalidRequest for bad arguments. BLAS threads are capped (`BlasLimit`) meanwhile.
        """
        if isinstance(top_k, bool) or int(top_k) != top_k or top_k < 1:
            raise InvalidRequest(f"top_k must be a positive integer, got {top_k!r}")
        if not 1 <= len(photos) <= MAX_QUERY_PHOTOS:
            raise InvalidRequest(f"1 to {MAX_QUERY_PHOTOS} photos of one surface, got {len(photos)}")
        validate_location(lat, lon)
        radius = self.radius_km if radius_km is None else float(radius_km)
        if not (radius > 0 and math.isfinite(radius)):
            raise InvalidRequest(f"radius_km must be a positive number, got {radius_km!r}")
        with self.blas.limit():
            result = self._search(photos, int(top_k), lat, lon, radius)
        if log:
            log_identification(self.store, result, photos, key_id, request_id, keep_photo_days)
        return result

    def _search(self, photos: Sequence[QueryPhoto], top_k: int, lat: float | None, lon: float | None,
                radius_km: float) -> IdentifyResult:
        timer = StageTimer()
        conf = self.query_conf
        images, grey = [], not needs_colour(conf.channel)  # grey: the colour decode freed at once
        for photo in photos:
            if photo.image is None and photo.image_bytes is None:
                raise InvalidRequest("no photo given")
            images.append(photo.image if photo.image is not None else
                          decode_image(bytes(photo.image_bytes), name=photo.name, max_side=conf.max_side, grey=grey))
        timer.lap("decode")
        queries = []
        for number, (photo, image) in enumerate(zip(photos, images)):
            signature, companion = self.maker.signatures(
                image, photo.mask, conf=conf, companion_keypoints=self.companion_plan.keypoints,
                submit=self._companion_executor.submit if self.companion_plan.thread else None)
            measures = measure_photo(image, signature.keypoints)
            if self.photo_limits is not None:
                check_photo(measures, self.photo_limits, photo.name, number)
            queries.append(QuerySignature(signature, companion, spatial_neighbours(signature.keypoints, self.gv_alpha),
                                          photo_size(image), measures))
        timer.lap("signature")
        first = self.search_signatures(queries, timer, top_k=top_k, lat=lat, lon=lon, radius_km=radius_km)
        return second_look(self, photos, images, queries, first, timer, top_k=top_k, lat=lat, lon=lon,
                           radius_km=radius_km)  # a novel answer: once more at other scales (query_scale)

    def search_signature(self, signature: Signature, companion: Signature | None, query_neighbours: np.ndarray,
                         query_size: tuple[int, int], timer: StageTimer, *, top_k: int = DEFAULT_TOP_K,
                         lat: float | None = None, lon: float | None = None,
                         radius_km: float | None = None) -> IdentifyResult:
        """The stages after the signature (pre-filter, GV, ranking, decision) for a query signature
        made by this identifier's `maker` at `query_conf` — so that one signature can be searched
        by several identifiers of one database (benchmarks/registry.py compares pre-filters so)."""
        return self.search_signatures([QuerySignature(signature, companion, query_neighbours, query_size)], timer,
                                      top_k=top_k, lat=lat, lon=lon, radius_km=radius_km)

    def search_signatures(self, queries: Sequence[QuerySignature], timer: StageTimer, *,
                          top_k: int = DEFAULT_TOP_K, lat: float | None = None, lon: float | None = None,
                          radius_km: float | None = None, admissible: np.ndarray | None = None) -> IdentifyResult:
        """`search_signature` of the photos of one surface: each is pre-filtered and verified on its
        own, their verified pairs ranked together (`rank_trees`) into one decision. `admissible`
        (n,) int64: only these photos are searched (the gallery's recalibration leaves a tree out)."""
        radius_km = self.radius_km if radius_km is None else radius_km
        self.sync.refresh_if_stale()
        if lat is not None and lon is not None:
            near = admissible_image_ids(self.store, lat, lon, radius_km, descriptor_model=self.descriptor_model,
                                        vocabulary_version=self.vocabulary_version)
            admissible = near if admissible is None else np.intersect1d(near, admissible)
        timer.lap("geo_filter")
        photos: list[VerifiedPhoto] = []
        searched = 0
        for number, q in enumerate(queries):
            found_ids, similarities, vote_pairs = self._candidates(q.signature, admissible)
            timer.lap("bow_search" if vote_pairs is None else "votes")  # what gave the candidates
            verified = self._verify(q.signature, q.companion, q.neighbours, found_ids, similarities, timer,
                                    vote_pairs)
            searched += len(verified)
            timer.lap("gv")
            more = other_photos(self.store, surfaces_to_complete(verified, COMPLETED_SURFACES),
                                {p.enrolled.image_id for p in verified}, descriptor_model=self.descriptor_model,
                                per_surface=COMPLETION_PHOTOS, admissible=admissible, query_bow=q.signature.bow)
            if more:
                verified += self._verify(q.signature, q.companion, q.neighbours, np.array(list(more), np.int64), more)
            photos += [replace(p, query=number) for p in verified]
        ranked = rank_trees([q.signature for q in queries], photos, max(top_k, 2))
        settings = self.decision_settings()
        decision = decide([c.score for c in ranked], settings.threshold, settings.min_margin)
        candidates = ranked if decision.ambiguous else ranked[:top_k]  # ambiguous: both trees
        timer.lap("aggregate")
        timer.total()
        first = queries[0]
        return IdentifyResult(
            novel=decision.novel, ambiguous=decision.ambiguous, margin=decision.margin,
            min_margin=settings.min_margin, threshold=settings.threshold,
            threshold_source=settings.threshold_source, candidates=candidates,
            timings_ms=timer.timings, query_keypoints=len(first.signature.keypoints),
            query_size=first.size, searched=searched,
            admissible_images=None if admissible is None else int(len(admissible)),
            descriptor_model=self.scoring_model,
            photos=[{"keypoints": len(q.signature.keypoints), "width": q.size[0], "height": q.size[1],
                     **({} if q.measures is None else q.measures.to_dict())} for q in queries])

    def _candidates(self, signature: Signature, admissible: np.ndarray | None
                    ) -> tuple[np.ndarray, dict[int, float], dict[int, np.ndarray] | None]:
        """The photos GV sees, best first: (image ids (m,), image id -> BoW cosine, image id ->
        vote pairs (P, 2) or None). With votes, the `candidates` photos most voted for by the
        query's descriptors, their BoW cosines from the BoW index; else the BoW search's top
        `candidates`."""
        voted = None if self.votes is None else self.votes.search(signature.descriptors, self.candidates, admissible)
        if voted is None:  # the bag of words: `prefilter=bow`, or while no vote index is built (`VotePrefilter`)
            found = self.sync.index.search(signature.bow, self.candidates, admissible)
            return found.ids, {int(i): float(s) for i, s in zip(found.ids, found.similarities)}, None
        cosines = self.sync.index.search(signature.bow, len(voted.ids), voted.ids) if len(voted.ids) else None
        similarities = {int(i): 0.0 for i in voted.ids}
        if cosines is not None:
            similarities.update({int(i): float(s) for i, s in zip(cosines.ids, cosines.similarities)})
        return voted.ids, similarities, voted.pairs

    def _verify(self, signature: Signature, companion: Signature | None, query_neighbours: np.ndarray,
                image_ids: np.ndarray, similarities: dict[int, float],
                timer: StageTimer | None = None, vote_pairs: dict[int, np.ndarray] | None = None
                ) -> list[VerifiedPhoto]:
        """GV of the query against the enrolled photos `image_ids` (n,), in that order, then the
        similarity check (`similarity_tolerance`; with a companion, on the union of both
        descriptors' matches): a photo scores the matches kept; similarities: image id -> BoW
        cosine. With `vote_pairs` (the vote pre-filter's neighbours per photo), a photo scores the
        larger of that and its vote check (`core.vote_check`). With `timer`, the loading is its
        "load" stage."""
        loaded = load_candidates(self.store, image_ids, descriptor_model=self.descriptor_model,
                                 gv_alpha=self.gv_alpha)
        enrolled = [loaded[int(i)] for i in image_ids if int(i) in loaded]
        if timer is not None:
            timer.lap("load")
        neighbours = [e.neighbours if e.neighbours is not None else spatial_neighbours(e.keypoints, self.gv_alpha)
                      for e in enrolled]
        putative: list[np.ndarray] = []
        verified = self._gv(signature.keypoints, signature.descriptors, query_neighbours,
                            [(e.descriptors, n) for e, n in zip(enrolled, neighbours)], putative=putative)
        scores = [len(pairs) for pairs in verified]
        if companion is not None:
            verified, scores, putative = self._companion_gv(signature, resolved(companion), query_neighbours,
                                                            enrolled, neighbours, verified, putative, timer)
        if self.similarity_tolerance is not None:
            verified = [similarity_check(signature.keypoints, e.keypoints, pairs, mutual, self.similarity_tolerance,
                                         self.check_model).pairs
                        for e, pairs, mutual in zip(enrolled, verified, putative)]
            scores = [len(pairs) for pairs in verified]
        if vote_pairs is not None:
            tolerance = self.similarity_tolerance or GV_SIMILARITY_TOLERANCE
            verified = list(verified)
            for i, e in enumerate(enrolled):
                pairs = vote_pairs.get(e.image_id)
                if pairs is not None and len(pairs) > scores[i]:
                    kept = vote_check(signature.keypoints, e.keypoints, pairs, tolerance)
                    if len(kept) > scores[i]:
                        verified[i], scores[i] = kept, len(kept)
        return [VerifiedPhoto(e, pairs, int(score), similarities[e.image_id])
                for e, pairs, score in zip(enrolled, verified, scores)]

    def _gv(self, keypoints: np.ndarray, descriptors: np.ndarray, neighbours: np.ndarray,
            databases: list[tuple[np.ndarray, np.ndarray]], putative: list[np.ndarray]) -> list[np.ndarray]:
        """`batched_geometric_verification` with this identifier's α, ρ and GV threads."""
        return batched_geometric_verification(keypoints, descriptors, neighbours, databases, self.gv_alpha,
                                              self.gv_rho, executor=self._gv_executor, putative=putative)

    def _companion_gv(self, signature: Signature, companion: Signature, query_neighbours: np.ndarray,
                      enrolled: list[CandidateSignature], neighbours: list[np.ndarray], verified: list[np.ndarray],
                      putative: list[np.ndarray], timer: StageTimer | None
                      ) -> tuple[list[np.ndarray], list[int], list[np.ndarray]]:
        """The companion's GV on the candidates SIFT verified best (`companion_plan.shortlist`; its
        rows loaded for those only), added to SIFT's (`companion.companion_gv`)."""
        if timer is not None:
            timer.lap("gv")
        chosen = shortlist([len(p) for p in verified], self.companion_plan.shortlist)
        rows = load_candidates(self.store, np.array([enrolled[i].image_id for i in chosen], np.int64),
                               descriptor_model=str(self.maker.companion_model), gv_alpha=self.gv_alpha)
        found = companion_gv(signature, strongest(companion, self.companion_plan.keypoints), query_neighbours, enrolled,
                             rows, neighbours, verified, putative, chosen, self.gv_alpha, self._gv)
        if timer is not None:
            timer.lap("companion")
        return found

    def companion_record(self) -> dict[str, int] | None:
        """What a calibration records of the companion's limits (`CompanionPlan.record`; None
        without a companion or for the full one)."""
        return None if self.maker.companion is None else self.companion_plan.record()

    def status(self) -> IdentifierStatus:
        """For /readyz and /metrics: enrolled images, index kind/size/generation, threshold, model."""
        counts = catalogue_counts(self.store, descriptor_model=self.descriptor_model,
                                  vocabulary_version=self.vocabulary_version)
        settings = self.decision_settings()
        index = self.sync.index
        return {
            "trees": counts.trees, "surfaces": counts.surfaces, "images": counts.images,
            "indexed_images": index.ntotal, "stale_images": counts.stale_images,
            "index_kind": index.kind, "index_generation": index.generation,
            "database_generation": self.store.index_generation(),
            "last_catch_up": self.sync.last_catch_up,
            "descriptor": self.maker.descriptor_name,
            "descriptor_model": self.descriptor_model, "companion_model": self.maker.companion_model,
            "images_without_companion": (0 if self.maker.companion_model is None else
                                         images_without_signature(self.store, self.maker.companion_model)),
            "vocabulary_version": self.vocabulary_version,
            "threshold": settings.threshold, "threshold_source": settings.threshold_source,
            "min_margin": settings.min_margin, "margin_source": settings.margin_source,
            "candidates": self.candidates, "query_max_side": self.query_conf.max_side,
            "radius_km": self.radius_km, "gv_alpha": self.gv_alpha, "gv_rho": self.gv_rho,
            "similarity_tolerance": self.similarity_tolerance,
            "prefilter": self.prefilter,
            "companion": companion_status(self.companion_plan, self.maker.companion_model),
            "votes": None if self.votes is None else self.votes.status(),
            **calibration_status(self.store, index.ntotal, settings.threshold_source),
        }


def open_identifier(store: Store, descriptor: str = "auto", precision: str = "int8",
                    weights_dir: Path | None = None, *, gv_alpha: int = GV_ALPHA, gv_rho: float = GV_RHO,
                    query_max_side: int | None = QUERY_MAX_SIDE,
                    similarity_tolerance: float | None = GV_SIMILARITY_TOLERANCE, prefilter: str = PREFILTER,
                    companion_plan: CompanionPlan = COMPANION_PLAN) -> Identifier:
    """`Identifier.open` with the backends of `resolve_descriptors` (``auto``: the served default)
    and the given GV α, ρ, similarity check, query working size and companion plan — what the
    `barkid index` and `barkid calibrate` steps open, so that they score as the service they serve
    does."""
    backend, companion = resolve_descriptors(descriptor, precision, weights_dir)
    return Identifier.open(store, backend=backend, companion=companion, gv_alpha=gv_alpha, gv_rho=gv_rho,
                           query_max_side=query_max_side, similarity_tolerance=similarity_tolerance,
                           prefilter=prefilter, companion_plan=companion_plan)
