"""`barkid eval DATA`: the thesis's retrieval protocol (§3.1–3.7) on any bark dataset.

    barkid eval DATA --descriptor sift,rootsift --scoring bow,lr,gv [--split test]
                     [--distractors N|sweep] [--vocabulary PATH] [--out DIR]
                     [--phi F --sigma S] [--grid-search] [--generalisation]

DATA is a crop folder tree ``<surface_id>/*.jpg`` (the published CropDataset layout, optional
``<stem>_mask.png`` and ``distractors/``), the output of `barkid align` (with its splits.json), or a
`barkid synth` folder, which is aligned first into ``OUT/aligned`` (split 40/10/50 % as thesis §3.4).

Experiments (all through the same `indexer.core.signatures` / `indexer.core.matching` code as the service):
- main (Table 3.4, figures 3.7, 3.8, 3.16): every photo of a test surface is a query against every
  other test photo (its surface's other photos are the relevant ones, 11 with 12 photos a surface)
  plus N distractors. P@1, R-Precision, mAP (± std over queries), AUC, best F1, R@25/50/100/200
  (Table 3.8), OS-PR / US-PR / ROC curves and score histograms as PNG.
- distractor sweep (Table 3.6, figures 3.11–3.13): 0, 600, 1600, 3300, 6700 added negatives, as far
  as there are distractors and as `--sweep-budget` allows; the report says how far it got.
- per-family generalisation (Table 3.5): the vocabulary comes from the training-split photos of one
  family and the queries from the other family; a learned descriptor takes, per source family, the
  model trained on that family alone (`--family-weights elm=DIR redpine=DIR`, each DIR holding the
  export of `barkid train --family F`) — without one that direction is skipped for it, since the
  all-family model has seen both families. `--generalisation-only` skips the main experiment.
- grid search of φ × σ (Table 3.1): 36 random validation queries against the validation photos,
  mAP for GV and LR; the chosen values are used for the main experiment and printed as presets.

The BoW vocabulary is trained on the training split's photos (never the test photos). Signatures
are cached on disk per (image, descriptor model, settings), so a rerun skips finished work.
Scores: BoW = -||b_q - b_i||², LR and GV = number of accepted matches; ranking ties are broken
pessimistically (`indexer.pipeline.metrics`).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from indexer.core import matching

from indexer.pipeline import metrics

from indexer.pipeline import plots
from indexer.pipeline.datasets import DatasetError, EvalDataset, EvalItem, is_synth_manifest, load_dataset
from indexer.core.signatures import (
    DESCRIPTORS,
    LEARNED_DESCRIPTORS,
    PRESET_SOURCES,
    BackendUnavailable,
    DescriptorBackend,
    Signature,
    SignatureConf,
    compute_signatures,
    make_backend,
    preset,
)
from indexer.core.vocabulary import Vocabulary, train_vocabulary

SCORINGS = ("bow", "lr", "gv")
SWEEP_LEVELS = (0, 600, 1600, 3300, 6700)
GRID_PHIS = (1.0, 1.5, 2.0)
GRID_SIGMAS = (0.0, 1.0, 2.0, 3.0)
REPORT_FORMAT = "barkid-eval/1"
TABLE_METRICS = (("P@1", "p_at_1", True), ("R-P", "r_precision", True), ("mAP", "map", True),
                 ("AUC", "auc", False), ("F1", "best_f1", False))
CURVE_POINTS = 101  # US-PR / ROC points kept in the JSON report


@dataclass(frozen=True)
class EvalConf:
    """Settings of `barkid eval` (see the module docstring and `cli`)."""

    descriptors: tuple[str, ...] = ("sift",)
    scorings: tuple[str, ...] = SCORINGS
    split: str = "test"
    train_split: str = "train"
    distractors: int = 0
    sweep: bool = False
    sweep_levels: tuple[int, ...] = SWEEP_LEVELS
    sweep_budget_s: float | None = None
    vocabulary: Path | None = None
    k: int = 1000
    max_clustered: int = 200_000
    phi: float | None = None
    sigma: float | None = None
    contrast_threshold: float | None = None
    patch_mode: str | None = None
    grid_search: bool = False
    grid_phis: tuple[float, ...] = GRID_PHIS
    grid_sigmas: tuple[float, ...] = GRID_SIGMAS
    grid_queries: int = 36
    grid_split: str = "validation"
    grid_only: bool = False
    generalisation: bool = False
    generalisation_only: bool = False
    family_weights: dict[str, Path] | None = None  # family → weights dir of a model trained on it alone
    max_surfaces: int | None = None
    generalisation_max_surfaces: int | None = None
    precision: str = "int8"
    weights_dir: Path | None = None
    cache_dir: Path | None = None
    align_split: tuple[float, float, float] = (0.4, 0.1, 0.5)
    lr_ratio: float = 0.8
    gv_alpha: int = 15
    gv_rho: float = 0.33
    gv_one_to_one: bool = True
    seed: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        if not self.descriptors:
            raise ValueError("give at least one descriptor")
        for name in self.descriptors:
            if name not in DESCRIPTORS:
                raise ValueError(f"unknown descriptor {name!r}; expected some of {', '.join(DESCRIPTORS)}")
        if not self.scorings:
            raise ValueError("give at least one scoring")
        for name in self.scorings:
            if name not in SCORINGS:
                raise ValueError(f"unknown scoring {name!r}; expected some of {', '.join(SCORINGS)}")
        if len(set(self.descriptors)) != len(self.descriptors) or len(set(self.scorings)) != len(self.scorings):
            raise ValueError("descriptors and scorings must not repeat")
        if self.distractors < 0:
            raise ValueError(f"--distractors must be >= 0 or 'sweep', got {self.distractors}")
        if any(level < 0 for level in self.sweep_levels) or list(self.sweep_levels) != sorted(set(self.sweep_levels)):
            raise ValueError(f"sweep levels must be increasing counts >= 0, got {self.sweep_levels}")
        if self.k < 2:
            raise ValueError(f"--k must be >= 2, got {self.k}")
        if self.vocabulary is not None and len(self.descriptors) != 1:
            raise ValueError("--vocabulary goes with exactly one --descriptor (a vocabulary belongs to one model)")
        for name, value in (("--max-surfaces", self.max_surfaces),
                            ("--generalisation-max-surfaces", self.generalisation_max_surfaces)):
            if value is not None and value < 2:
                raise ValueError(f"{name} must be >= 2, got {value}")
        if self.generalisation_only and not self.generalisation:
            raise ValueError("--generalisation-only needs --generalisation")
        if self.family_weights and not self.generalisation:
            raise ValueError("--family-weights goes with --generalisation")
        if self.grid_only and not self.grid_search:
            raise ValueError("--grid-only needs --grid-search")
        if self.grid_queries < 1:
            raise ValueError(f"--grid-queries must be >= 1, got {self.grid_queries}")
        if self.sweep_budget_s is not None and self.sweep_budget_s < 0:
            raise ValueError("--sweep-budget must be >= 0 seconds")


# --------------------------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------------------------


def _one_blas_thread():
    """Single-threaded BLAS for the many small per-pair GEMMs: on a shared machine OpenBLAS threads
    spin against each other (measured under load: 3.0 ms per LR+GV comparison with one thread,
    31.6 ms with two). A no-op without threadpoolctl."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def score_block(queries: list[Signature], database: list[Signature], scorings: tuple[str, ...],
                conf: EvalConf, self_columns: np.ndarray | None = None,
                neighbours: dict[int, np.ndarray] | None = None, progress: bool = True,
                desc: str = "scoring") -> dict[str, np.ndarray]:
    """Scores of every query against every database signature, per scoring.

    Returns {scoring: (Q, n) float64}, higher = more similar (BoW: -l2²; LR, GV: match counts).
    self_columns (Q,): the database column of each query itself (-1 = none); it gets NaN.
    One descriptor distance table (`matching.match_table`) per pair serves both LR and GV, and
    the spatial neighbours of each photo are computed once (`neighbours`, keyed by id()).
    """
    nq, ndb = len(queries), len(database)
    out = {s: np.zeros((nq, ndb), np.float64) for s in scorings}
    if "bow" in scorings and nq and ndb:
        if any(s.bow is None for s in queries + database):
            raise ValueError("BoW scoring needs signatures with a BoW (no vocabulary given?)")
        bows = np.stack([s.bow for s in database])
        for row, q in enumerate(queries):
            out["bow"][row] = -matching.bow_distance(q.bow, bows)
    pairwise = [s for s in scorings if s in ("lr", "gv")]
    if pairwise and nq and ndb:
        cache = neighbours if neighbours is not None else {}

        def nb(sig: Signature) -> np.ndarray:
            key = id(sig)
            if key not in cache:
                cache[key] = matching.spatial_neighbours(sig.keypoints, conf.gv_alpha)
            return cache[key]

        with _one_blas_thread(), tqdm(total=nq * ndb, desc=desc, unit="pair", disable=not progress,
                                      mininterval=1.0) as bar:
            for row, q in enumerate(queries):
                skip = -1 if self_columns is None else int(self_columns[row])
                nb_q = nb(q) if "gv" in pairwise else None
                for col, d in enumerate(database):
                    if col == skip:
                        continue
                    table = matching.match_table(q.descriptors, d.descriptors)
                    if "lr" in pairwise:
                        out["lr"][row, col] = matching.lowe_ratio(
                            q.descriptors, d.descriptors, conf.lr_ratio, table=table).score
                    if "gv" in pairwise:
                        out["gv"][row, col] = matching.geometric_verification(
                            q.keypoints, q.descriptors, d.keypoints, d.descriptors, conf.gv_alpha,
                            conf.gv_rho, conf.gv_one_to_one, table=table, neighbours_q=nb_q,
                            neighbours_db=nb(d)).score
                bar.update(ndb)
    if self_columns is not None:
        rows = np.flatnonzero(np.asarray(self_columns) >= 0)
        for matrix in out.values():
            matrix[rows, np.asarray(self_columns)[rows]] = np.nan
    return out


def _thin(x: np.ndarray, y: np.ndarray, n: int = CURVE_POINTS) -> tuple[list, list]:
    if len(x) > n:
        keep = np.unique(np.linspace(0, len(x) - 1, n).round().astype(int))
        x, y = x[keep], y[keep]
    return [round(float(v), 5) for v in x], [None if not np.isfinite(v) else round(float(v), 5) for v in y]


def summarise_scores(scores: np.ndarray, relevant: np.ndarray) -> tuple[dict, dict]:
    """Metrics and curves of one experiment.

    scores (Q, n) float64 with NaN where a pair is not scored (the query itself); relevant (Q, n)
    bool. Returns (summary of `indexer.pipeline.metrics.summarise`, curves {os_pr, us_pr, roc} as lists).
    """
    valid = np.isfinite(scores)
    per_scores = [scores[q][valid[q]] for q in range(len(scores))]
    per_relevant = [relevant[q][valid[q]] for q in range(len(scores))]
    summary = metrics.summarise(per_scores, per_relevant)
    sizes = {int(r.sum()) for r in per_relevant}
    levels = None if len(sizes) == 1 else np.linspace(0.1, 1.0, 10)
    recall, precision = metrics.mean_os_pr_curve(per_scores, per_relevant, recall_levels=levels)
    pooled_s = np.concatenate(per_scores)
    pooled_r = np.concatenate(per_relevant)
    us_recall, us_precision, _ = metrics.us_pr_curve(pooled_s, pooled_r)
    fpr, tpr, _ = metrics.roc_curve(pooled_s, pooled_r)
    curves = {
        "os_pr": ([round(float(v), 5) for v in recall], [round(float(v), 5) for v in precision]),
        "us_pr": _thin(us_recall, us_precision),
        "roc": _thin(fpr, tpr),
        "relevant_scores": pooled_s[pooled_r],
        "non_relevant_scores": pooled_s[~pooled_r],
    }
    return summary, curves


# --------------------------------------------------------------------------------------------
# Descriptor set-up: backend, settings, signatures, vocabulary
# --------------------------------------------------------------------------------------------


@dataclass
class DescriptorSetup:
    name: str
    backend: DescriptorBackend
    conf: SignatureConf
    source: str


def _setup(name: str, conf: EvalConf, phi: float | None = None, sigma: float | None = None,
           source: str | None = None, weights_dir: Path | None = None) -> DescriptorSetup:
    backend = make_backend(name, conf.precision, weights_dir or conf.weights_dir,
                           patch_mode=conf.patch_mode or "oriented")
    sconf = preset(name, phi=phi if phi is not None else conf.phi,
                   sigma=sigma if sigma is not None else conf.sigma, patch_mode=conf.patch_mode,
                   contrast_threshold=conf.contrast_threshold)
    if source is None:
        overridden = conf.phi is not None or conf.sigma is not None or conf.contrast_threshold is not None
        source = "command line --phi/--sigma/--contrast-threshold" if overridden else PRESET_SOURCES[name]
    return DescriptorSetup(name, backend, sconf, source)


class Runner:
    """Holds the dataset, the cache folders and the per-photo signatures of one `barkid eval`."""

    def __init__(self, dataset: EvalDataset, conf: EvalConf, out: Path) -> None:
        self.dataset = dataset
        self.conf = conf
        self.out = out
        self.cache = Path(conf.cache_dir) if conf.cache_dir else out / "cache"
        self.timing: dict[str, float] = {}
        self.pairs = 0
        self.pair_seconds = 0.0

    def _tick(self, key: str, seconds: float) -> None:
        self.timing[key] = round(self.timing.get(key, 0.0) + seconds, 3)

    def signatures(self, setup: DescriptorSetup, items: list[EvalItem], label: str) -> list[Signature]:
        started = time.perf_counter()
        sigs = compute_signatures([(i.path, i.mask_path) for i in items], setup.backend, setup.conf,
                                  cache_dir=self.cache / "signatures", progress=self.conf.progress,
                                  desc=f"signatures {setup.name} {label}")
        self._tick(f"signatures_{setup.name}", time.perf_counter() - started)
        return sigs

    def vocabulary(self, setup: DescriptorSetup, train_items: list[EvalItem], label: str) -> Vocabulary:
        """The vocabulary of `setup` trained on `train_items` (cached), or --vocabulary."""
        conf = self.conf
        if conf.vocabulary is not None:
            vocabulary = Vocabulary.load(conf.vocabulary)
            if vocabulary.descriptor_model != setup.backend.model_id:
                raise ValueError(f"--vocabulary {conf.vocabulary} was built for {vocabulary.descriptor_model!r}, "
                                 f"not for {setup.backend.model_id!r}")
            return vocabulary
        if not train_items:
            raise ValueError(f"no training photos for the {setup.name} vocabulary ({label})")
        names = "\n".join(f"{i.path}:{i.path.stat().st_size}" for i in train_items)
        key = hashlib.sha256(f"{setup.backend.model_id}|{setup.conf.key()}|{conf.k}|{conf.seed}|"
                             f"{conf.max_clustered}|{names}".encode()).hexdigest()[:16]
        path = self.cache / "vocabularies" / f"{setup.name}-{key}.npz"
        if path.is_file():
            try:
                return Vocabulary.load(path)
            except ValueError:
                path.unlink()
        sigs = self.signatures(setup, train_items, f"train ({label})")
        started = time.perf_counter()
        vocabulary = train_vocabulary([s.descriptors for s in sigs], k=conf.k, seed=conf.seed,
                                      descriptor_model=setup.backend.model_id,
                                      max_descriptors=conf.max_clustered)
        self._tick(f"vocabulary_{setup.name}", time.perf_counter() - started)
        vocabulary.save(path)
        return vocabulary

    def _scores_path(self, queries: list[Signature], database: list[Signature], pairwise: tuple[str, ...],
                     self_columns: np.ndarray | None) -> Path:
        """Cache file of LR / GV scores: keyed by the signatures' content and the scoring settings."""
        conf = self.conf
        digest = hashlib.sha256(json.dumps([pairwise, conf.lr_ratio, conf.gv_alpha, conf.gv_rho,
                                            conf.gv_one_to_one]).encode())
        digest.update(b"none" if self_columns is None else np.asarray(self_columns, np.int64).tobytes())
        for group in (queries, database):
            digest.update(f"|{len(group)}|".encode())
            for sig in group:
                digest.update(sig.descriptor_model.encode())
                digest.update(np.ascontiguousarray(sig.keypoints).tobytes())
                digest.update(np.ascontiguousarray(sig.descriptors).tobytes())
        return self.cache / "scores" / f"{digest.hexdigest()[:24]}.npz"

    def score(self, queries, database, scorings, self_columns=None, neighbours=None, desc="scoring"):
        """`score_block`, with the LR / GV matrices cached on disk (they are the slow part), so a
        rerun, or a run stopped half-way, does not score the same pairs again."""
        started = time.perf_counter()
        pairwise = tuple(s for s in scorings if s != "bow")
        cached: dict[str, np.ndarray] = {}
        path = self._scores_path(queries, database, pairwise, self_columns) if pairwise else None
        if path is not None and path.is_file():
            try:
                with np.load(path, allow_pickle=False) as data:
                    cached = {s: data[s] for s in pairwise}
            except (OSError, KeyError, ValueError):
                cached = {}
        todo = tuple(s for s in scorings if s not in cached)
        result = score_block(queries, database, todo, self.conf, self_columns, neighbours,
                             self.conf.progress, desc) if todo else {}
        elapsed = time.perf_counter() - started
        if path is not None and not cached:
            self.pairs += len(queries) * len(database) - (0 if self_columns is None else len(queries))
            self.pair_seconds += elapsed
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.tmp")
            with open(tmp, "wb") as handle:
                np.savez(handle, **{s: result[s] for s in pairwise})
            tmp.replace(path)
        result.update(cached)
        self._tick("scoring", elapsed)
        return result


def _with_bow(sigs: list[Signature], vocabulary: Vocabulary | None) -> list[Signature]:
    if vocabulary is not None:
        for s in sigs:
            s.bow = vocabulary.bow(s.descriptors, descriptor_model=s.descriptor_model)
    return sigs


def _limit_surfaces(dataset: EvalDataset, surfaces: list[str], limit: int | None, seed: int) -> list[str]:
    """At most `limit` surfaces, families interleaved so both stay represented (deterministic)."""
    if limit is None or len(surfaces) <= limit:
        return sorted(surfaces)
    by_family: dict[str, list[str]] = {}
    for s in sorted(surfaces):
        by_family.setdefault(dataset.family_of(s), []).append(s)
    rng = np.random.default_rng(seed)
    queues = [[ids[i] for i in rng.permutation(len(ids))] for _, ids in sorted(by_family.items())]
    chosen: list[str] = []
    while len(chosen) < limit:
        for queue in queues:
            if queue and len(chosen) < limit:
                chosen.append(queue.pop(0))
    return sorted(chosen)


def _relevance(query_items: list[EvalItem], db_items: list[EvalItem]) -> np.ndarray:
    q = np.array([i.surface_id for i in query_items], object)
    d = np.array([i.surface_id if not i.is_distractor else "\0distractor" for i in db_items], object)
    return q[:, None] == d[None, :]


def _check_queries(query_items: list[EvalItem], what: str) -> None:
    counts: dict[str, int] = {}
    for item in query_items:
        counts[item.surface_id] = counts.get(item.surface_id, 0) + 1
    lonely = [s for s, n in counts.items() if n < 2]
    if lonely:
        raise ValueError(f"{what}: surfaces with a single photo have no relevant photo to find: {lonely[:5]}")
    if len(counts) < 2:
        raise ValueError(f"{what}: needs at least two surfaces, got {len(counts)}")


# --------------------------------------------------------------------------------------------
# Experiments
# --------------------------------------------------------------------------------------------


def run_retrieval(runner: Runner, setup: DescriptorSetup, test_surfaces: list[str],
                  train_items: list[EvalItem], levels: list[int], label: str) -> dict:
    """Queries = photos of `test_surfaces` against each other plus the first N distractors for N
    in `levels` (distractors drawn once in a seeded order, so each level adds to the previous).

    LR / GV levels stop when the predicted time of the next one would pass --sweep-budget; BoW
    goes as far as there are distractors. Returns {"levels": {N: {scoring: (summary, curves)}},
    "reached": {scoring: N}, "notes", "n_queries", ...}.
    """
    conf = runner.conf
    scorings = conf.scorings
    query_items = runner.dataset.photos_of(test_surfaces)
    _check_queries(query_items, label)
    vocabulary = runner.vocabulary(setup, train_items, label) if "bow" in scorings else None
    query_sigs = _with_bow(runner.signatures(setup, query_items, label), vocabulary)
    nq = len(query_sigs)
    pool = runner.dataset.distractors
    notes: list[str] = []
    wanted_levels = sorted(set(levels))
    effective = sorted({min(level, len(pool)) for level in wanted_levels})
    if wanted_levels[-1] > len(pool):
        notes.append(f"asked for up to {wanted_levels[-1]} distractors; the dataset has {len(pool)}")
    order = np.random.default_rng(conf.seed).permutation(len(pool))
    distractor_items = [pool[i] for i in order[: effective[-1]]]
    relevant = _relevance(query_items, query_items + distractor_items)
    neighbours: dict[int, np.ndarray] = {}
    t0 = time.perf_counter()
    first = runner.score(query_sigs, query_sigs, scorings, np.arange(nq), neighbours,
                         desc=f"{setup.name} {label} queries")
    seconds_per_pair = (time.perf_counter() - t0) / max(nq * (nq - 1), 1)
    blocks = {s: [first[s]] for s in scorings}
    columns = {s: 0 for s in scorings}  # distractor columns scored so far
    stopped: set[str] = set()
    distractor_sigs: list[Signature] = []
    sweep_started = time.perf_counter()
    results: dict[int, dict] = {}
    for level in effective:
        if level > len(distractor_sigs):
            new_items = distractor_items[len(distractor_sigs):level]
            distractor_sigs += _with_bow(runner.signatures(
                setup, new_items, f"distractors {len(distractor_sigs)}-{level}"), vocabulary)
        todo = [s for s in scorings if s not in stopped and columns[s] < level]
        pairwise = [s for s in todo if s != "bow"]
        if pairwise and conf.sweep_budget_s is not None:
            predicted = nq * (level - columns[pairwise[0]]) * seconds_per_pair
            if time.perf_counter() - sweep_started + predicted > conf.sweep_budget_s:
                stopped.update(pairwise)
                notes.append(f"{'/'.join(s.upper() for s in pairwise)} stopped before {level} distractors: "
                             f"predicted {predicted:.0f} s would pass the {conf.sweep_budget_s:.0f} s budget")
                todo = [s for s in todo if s == "bow"]
        if todo:
            start = min(columns[s] for s in todo)
            block = runner.score(query_sigs, distractor_sigs[start:level], tuple(todo), None, neighbours,
                                 desc=f"{setup.name} {label} distractors {start}-{level}")
            for s in todo:
                blocks[s].append(block[s])
                columns[s] = level
        results[level] = {}
        for s in scorings:
            if s in stopped:
                continue
            scores = np.concatenate(blocks[s], axis=1)
            results[level][s] = summarise_scores(scores, relevant[:, : nq + level])
    reached = {s: max(n for n, r in results.items() if s in r) for s in scorings}
    keypoints = np.array([len(s) for s in query_sigs], float)
    return {"levels": results, "reached": reached, "notes": notes, "n_queries": nq,
            "n_distractors_available": len(pool),
            "vocabulary": None if vocabulary is None else {"version": vocabulary.version, **vocabulary.params},
            "keypoints_mean": float(keypoints.mean()), "keypoints_std": float(keypoints.std())}


def run_grid(runner: Runner, name: str) -> dict:
    """Table 3.1: mAP (and P@1) of GV and LR over φ × σ, on random validation queries."""
    conf = runner.conf
    dataset = runner.dataset
    val_surfaces = dataset.split(conf.grid_split)
    items = dataset.photos_of(val_surfaces)
    _check_queries(items, f"grid search ({conf.grid_split} split)")
    rng = np.random.default_rng(conf.seed)
    n_queries = min(conf.grid_queries, len(items))
    query_rows = np.sort(rng.choice(len(items), n_queries, replace=False))
    query_items = [items[i] for i in query_rows]
    relevant = _relevance(query_items, items)
    scorings = ("gv", "lr")
    cells = []
    for phi in conf.grid_phis:
        for sigma in conf.grid_sigmas:
            setup = _setup(name, conf, phi=phi, sigma=sigma, source="grid search")
            sigs = runner.signatures(setup, items, f"grid φ={phi:g} σ={sigma:g}")
            scores = runner.score([sigs[i] for i in query_rows], sigs, scorings, query_rows,
                                  desc=f"grid {name} φ={phi:g} σ={sigma:g}")
            cell = {"phi": phi, "sigma": sigma, "keypoints_mean": float(np.mean([len(s) for s in sigs]))}
            for s in scorings:
                summary, _ = summarise_scores(scores[s], relevant)
                cell[s] = {k: summary[k] for k in ("map", "p_at_1", "r_precision", "auc", "best_f1")}
            cells.append(cell)
    best_scoring = max(scorings, key=lambda s: max(c[s]["map"] for c in cells))
    best = max(cells, key=lambda c: (c[best_scoring]["map"], c[best_scoring]["p_at_1"], -c["phi"], -c["sigma"]))
    return {"descriptor": name, "n_queries": n_queries, "n_database": len(items), "split": conf.grid_split,
            "validation_surfaces": len(val_surfaces), "cells": cells, "best_scoring": best_scoring,
            "chosen": {"phi": best["phi"], "sigma": best["sigma"], "map": best[best_scoring]["map"]}}


# --------------------------------------------------------------------------------------------
# Reports
# --------------------------------------------------------------------------------------------


def _fmt(summary: dict, key: str, with_std: bool) -> str:
    value = summary.get(key)
    if value is None or not np.isfinite(value):
        return "–"
    return f"{value:.3f} ±{summary[key + '_std']:.3f}" if with_std else f"{value:.3f}"


def _label(descriptor: str) -> str:
    return {"sift": "SIFT", "rootsift": "RootSIFT", "deepbark": "DeepBark", "squeezebark": "SqueezeBark"}[descriptor]


def _retrieval_table(rows: list[tuple[str, str, dict]]) -> list[str]:
    lines = ["| Descriptor | Scoring | " + " | ".join(m for m, _, _ in TABLE_METRICS) + " |",
             "|---|---|" + "---|" * len(TABLE_METRICS)]
    for descriptor, scoring, summary in rows:
        lines.append(f"| {descriptor} | {scoring.upper()} | "
                     + " | ".join(_fmt(summary, key, std) for _, key, std in TABLE_METRICS) + " |")
    return lines


def write_markdown(report: dict, path: Path) -> Path:
    """The report laid out like the thesis's tables (3.4, 3.8, 3.6, 3.5, 3.1)."""
    lines = [f"# barkid eval — {report['dataset']['root']}", ""]
    d = report["dataset"]
    lines += [f"Dataset: {d['layout']} layout, {d['surfaces']} surfaces, {d['photos']} photos, "
              f"{d['distractors']} distractors; test split `{report['conf']['split']}` "
              f"({d['test_surfaces']} surfaces); vocabulary from split `{report['conf']['train_split']}` "
              f"({d['train_surfaces']} surfaces), k = {report['conf']['k']}.", ""]
    for note in d.get("notes", []):
        lines.append(f"- {note}")
    lines.append("")
    lines += ["## Settings per descriptor", "",
              "| Descriptor | model | φ | σ | γ | patch mode | keypoints/photo | source |", "|---|---|---|---|---|---|---|---|"]
    for entry in report["descriptors"]:
        c = entry["signature_conf"]
        label = _label(entry["descriptor"]) + (f" ({entry['family']} model)" if entry.get("family") else "")
        keypoints = (f"{entry['keypoints_mean']:.1f} ±{entry['keypoints_std']:.1f}" if "keypoints_mean" in entry
                     else "–")
        lines.append(f"| {label} | `{entry['model_id']}` | {c['phi']:g} | {c['sigma']:g} | "
                     f"{c['max_keypoints']} | {c['patch_mode']} | {keypoints} | {entry['source']} |")
    lines.append("")
    main = report.get("main", [])
    if main:
        n = main[0]["summary"]["n_queries"]
        lines += [f"## Retrieval (Table 3.4 layout): {n} queries, {main[0]['distractors']} distractors", ""]
        lines += _retrieval_table([(_label(r["descriptor"]), r["scoring"], r["summary"]) for r in main])
        lines += ["", "Mean ± std over queries for P@1, R-P and mAP; AUC and best F1 on all scores pooled.", ""]
        bow = [r for r in main if r["scoring"] == "bow"]
        if bow:
            lines += ["### BoW as a pre-filter (Table 3.8 layout)", "",
                      "| Descriptor | R@25 | R@50 | R@100 | R@200 |", "|---|---|---|---|---|"]
            for r in bow:
                s = r["summary"]
                lines.append(f"| {_label(r['descriptor'])}-{r['distractors']} | "
                             + " | ".join(f"{s[f'recall_at_{k}']:.3f}" for k in metrics.RECALL_AT) + " |")
            lines.append("")
    for sweep in report.get("sweep", []):
        levels = sorted({int(level) for r in sweep["rows"] for level in r["levels"]})
        lines += [f"## Distractor sweep, {_label(sweep['descriptor'])} (Table 3.6 layout)", "",
                  f"Reached: {', '.join(f'{s.upper()} {n}' for s, n in sweep['reached'].items())} added negatives "
                  f"(asked {', '.join(str(x) for x in sweep['asked'])}; {sweep['available']} available).", ""]
        lines += ["| Scoring | Metric | " + " | ".join(str(x) for x in levels) + " |",
                  "|---|---|" + "---|" * len(levels)]
        for r in sweep["rows"]:
            for metric, key, std in TABLE_METRICS:
                cells = [(_fmt(r["levels"][str(x)], key, std) if str(x) in r["levels"] else "–") for x in levels]
                lines.append(f"| {r['scoring'].upper()} | {metric} | " + " | ".join(cells) + " |")
        lines.append("")
        for note in sweep.get("notes", []):
            lines.append(f"- {note}")
        lines.append("")
    gen = report.get("generalisation", [])
    if gen:
        lines += ["## Generalisation across families (Table 3.5 layout)", "",
                  "Vocabulary from the training-split photos of the first family and, for a learned "
                  "descriptor, the model trained on that family alone; queries from the second family.", ""]
        lines += _retrieval_table([(f"{_label(r['descriptor'])} ({r['direction']})", r["scoring"], r["summary"])
                                   for r in gen])
        lines.append("")
    for grid in report.get("grid", []):
        lines += [f"## Grid search φ × σ, {_label(grid['descriptor'])} (Table 3.1 layout)", "",
                  f"mAP of {grid['n_queries']} random `{grid['split']}` queries against the {grid['n_database']} "
                  f"photos of that split ({grid['validation_surfaces']} surfaces).", ""]
        sigmas = sorted({c["sigma"] for c in grid["cells"]})
        lines += ["| φ | " + " | ".join(f"GV σ={s:g}" for s in sigmas) + " | "
                  + " | ".join(f"LR σ={s:g}" for s in sigmas) + " |",
                  "|---|" + "---|" * (2 * len(sigmas))]
        for phi in sorted({c["phi"] for c in grid["cells"]}):
            cells = {c["sigma"]: c for c in grid["cells"] if c["phi"] == phi}
            lines.append(f"| {phi:g} | " + " | ".join(f"{cells[s]['gv']['map']:.3f}" for s in sigmas) + " | "
                         + " | ".join(f"{cells[s]['lr']['map']:.3f}" for s in sigmas) + " |")
        ch = grid["chosen"]
        lines += ["", f"Chosen: φ = {ch['phi']:g}, σ = {ch['sigma']:g} (best {grid['best_scoring'].upper()} "
                  f"mAP {ch['map']:.3f}).", ""]
    t = report["timing"]
    timing = (f"- LR + GV: {t['ms_per_pair']:.2f} ms per comparison ({t['pairs']} comparisons scored in this run, "
              f"one thread)" if t.get("pairs") else "- LR + GV: every score came from the cache")
    lines += ["## Timing", "", timing, f"- total {t.get('total_s', 0):.0f} s", ""]
    if report.get("figures"):
        lines += ["## Figures", ""] + [f"- `{f}`" for f in report["figures"]] + [""]
    lines += ["Command:", "", "```", report["command"], "```", ""]
    path.write_text("\n".join(lines))
    return path


def _curve_label(descriptor: str, scoring: str, extra: str = "") -> str:
    return f"{_label(descriptor)} {scoring.upper()}{extra}"


# --------------------------------------------------------------------------------------------
# The step
# --------------------------------------------------------------------------------------------


def _prepare_data(inputs: Path, out: Path, conf: EvalConf) -> Path:
    """A synth folder is aligned into OUT/aligned first (reused when already there)."""
    if is_synth_manifest(inputs) and not (inputs / "CropDataset").is_dir():
        aligned = out / "aligned"
        if not (aligned / "alignment.json").is_file():
            from indexer.pipeline import align

            align.main(align.AlignConf(split=conf.align_split, seed=conf.seed, progress=conf.progress),
                       inputs, aligned)
        return aligned
    return inputs


def _check_splits(dataset: EvalDataset, conf: EvalConf) -> None:
    """The splits the experiments need exist and are disjoint (raises ValueError)."""
    test, train = set(dataset.split(conf.split)), set(dataset.split(conf.train_split))
    if test & train:
        raise ValueError(f"splits {conf.split!r} and {conf.train_split!r} share surfaces")
    if not test:
        raise ValueError(f"split {conf.split!r} has no surfaces")
    if "bow" in conf.scorings and not train and conf.vocabulary is None:
        raise ValueError(f"split {conf.train_split!r} has no surfaces to train the BoW vocabulary on")
    if conf.grid_search:
        dataset.split(conf.grid_split)


def _main_experiment(runner: Runner, report: dict, setup: DescriptorSetup, test_surfaces: list[str],
                     train_items: list[EvalItem], main_curves: dict, figures_dir: Path, figure) -> None:
    """Table 3.4 (and, with --distractors sweep, Table 3.6) for one descriptor, into `report`."""
    conf, name = runner.conf, setup.name
    levels = list(conf.sweep_levels) if conf.sweep else [conf.distractors]
    result = run_retrieval(runner, setup, test_surfaces, train_items, levels, conf.split)
    report["descriptors"].append({
        "descriptor": name, "model_id": setup.backend.model_id, "signature_conf": asdict(setup.conf),
        "source": setup.source, "vocabulary": result["vocabulary"],
        "keypoints_mean": result["keypoints_mean"], "keypoints_std": result["keypoints_std"]})
    first = min(result["levels"])
    for scoring, (summary, curves) in result["levels"][first].items():
        report["main"].append({"descriptor": name, "scoring": scoring, "distractors": first,
                               "summary": summary, "curves": {k: curves[k] for k in ("os_pr", "us_pr", "roc")}})
        label = _curve_label(name, scoring)
        for kind in main_curves:
            main_curves[kind][label] = curves[kind]
        path = plots.plot_score_histograms(
            curves["relevant_scores"], curves["non_relevant_scores"],
            figures_dir / f"histogram_{name}_{scoring}.png",
            title=f"{label}: scores of relevant / non-relevant pairs",
            xlabel="-BoW l2² distance" if scoring == "bow" else "accepted matches")
        figure(path)
    if conf.sweep:
        rows = []
        sweep_curves: dict[str, dict] = {"os_pr": {}, "us_pr": {}, "roc": {}}
        for scoring in conf.scorings:
            levels_done = {str(n): result["levels"][n][scoring][0] for n in sorted(result["levels"])
                           if scoring in result["levels"][n]}
            rows.append({"scoring": scoring, "levels": levels_done})
            for n in sorted(result["levels"]):
                if scoring in result["levels"][n]:
                    curves = result["levels"][n][scoring][1]
                    for kind in sweep_curves:
                        sweep_curves[kind][f"{scoring.upper()} {n}"] = curves[kind]
        report["sweep"].append({"descriptor": name, "asked": list(conf.sweep_levels),
                                "available": result["n_distractors_available"],
                                "reached": result["reached"], "rows": rows, "notes": result["notes"]})
        for kind, fn in (("os_pr", plots.plot_os_pr), ("us_pr", plots.plot_us_pr), ("roc", plots.plot_roc)):
            figure(fn(sweep_curves[kind], figures_dir / f"sweep_{name}_{kind}.png",
                      title=f"{_label(name)}: {kind.upper().replace('_', '-')} with added negatives"))


def _generalisation(runner: Runner, report: dict, name: str, gen_curves: dict,
                    phi: float | None, sigma: float | None, source: str | None) -> None:
    """Table 3.5 for one descriptor: vocabulary (and learned model) from one family, queries from
    the other; every ordered pair of families, into `report`."""
    conf, dataset = runner.conf, runner.dataset
    families = sorted(f for f, ids in dataset.by_family.items() if len(ids) >= 2)
    if len(families) < 2:
        report["dataset"]["notes"].append("generalisation skipped: fewer than two families with surfaces")
        return
    train_split = set(dataset.split(conf.train_split))
    if conf.generalisation_only and name not in LEARNED_DESCRIPTORS:
        record = _setup(name, conf, phi, sigma, source)
        report["descriptors"].append({"descriptor": name, "model_id": record.backend.model_id,
                                      "signature_conf": asdict(record.conf), "source": record.source})
    for source_family in families:
        if name not in LEARNED_DESCRIPTORS:
            family_setup = _setup(name, conf, phi, sigma, source)
        else:
            folder = (conf.family_weights or {}).get(source_family)
            if folder is None:
                report["dataset"]["notes"].append(
                    f"generalisation {source_family}→…: skipped for {name}, no model trained on "
                    f"{source_family} alone (--family-weights {source_family}=DIR)")
                continue
            family_setup = _setup(name, conf, phi, sigma, source, weights_dir=folder)
            if conf.generalisation_only:
                report["descriptors"].append({"descriptor": name, "family": source_family,
                                              "model_id": family_setup.backend.model_id,
                                              "signature_conf": asdict(family_setup.conf),
                                              "source": family_setup.source})
        source_surfaces = [s for s in dataset.by_family[source_family] if s in train_split]
        vocabulary_items = dataset.photos_of(source_surfaces or dataset.by_family[source_family])
        for target_family in families:
            if source_family == target_family:
                continue
            direction = f"{source_family}→{target_family}"
            limit = conf.generalisation_max_surfaces or conf.max_surfaces
            targets = _limit_surfaces(dataset, dataset.by_family[target_family], limit, conf.seed)
            gen = run_retrieval(runner, family_setup, targets, vocabulary_items, [0], direction)
            for scoring, (summary, curves) in gen["levels"][0].items():
                report["generalisation"].append({"descriptor": name, "direction": direction, "scoring": scoring,
                                                 "model_id": family_setup.backend.model_id,
                                                 "query_surfaces": len(targets), "summary": summary})
                for kind in gen_curves:
                    gen_curves[kind][_curve_label(name, scoring, f" ({direction})")] = curves[kind]


def main(conf: EvalConf, inputs: Path, out: Path, command: str = "") -> Path:
    """Run the experiments of `conf` on the dataset at `inputs`; writes OUT/report.json,
    OUT/report.md and OUT/figures/*.png. Returns the path of report.json."""
    started = time.perf_counter()
    out = Path(out)
    for name in conf.descriptors:  # raises BackendUnavailable before anything is written
        if not (conf.generalisation_only and name in LEARNED_DESCRIPTORS):
            make_backend(name, conf.precision, conf.weights_dir)
        if name in LEARNED_DESCRIPTORS:
            for folder in (conf.family_weights or {}).values():
                make_backend(name, conf.precision, folder)
    if not is_synth_manifest(Path(inputs)):  # check the dataset before anything is written
        _check_splits(load_dataset(inputs, seed=conf.seed), conf)
    out.mkdir(parents=True, exist_ok=True)
    dataset = load_dataset(_prepare_data(Path(inputs), out, conf), seed=conf.seed)
    _check_splits(dataset, conf)
    runner = Runner(dataset, conf, out)
    test_surfaces = _limit_surfaces(dataset, dataset.split(conf.split), conf.max_surfaces, conf.seed)
    train_surfaces = dataset.split(conf.train_split)
    train_items = dataset.photos_of(train_surfaces)
    figures_dir = out / "figures"
    report: dict = {
        "format": REPORT_FORMAT, "command": command or "barkid eval (API)",
        "conf": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(conf).items()},
        "dataset": {"root": str(dataset.root), "layout": dataset.layout, "surfaces": len(dataset.surfaces),
                    "photos": sum(not i.is_distractor for i in dataset.items),
                    "distractors": len(dataset.distractors), "test_surfaces": len(test_surfaces),
                    "train_surfaces": len(train_surfaces), "notes": dataset.notes,
                    "splits": {k: len(v) for k, v in dataset.splits.items()}},
        "descriptors": [], "main": [], "sweep": [], "generalisation": [], "grid": [], "figures": [],
    }
    main_curves: dict[str, dict] = {"os_pr": {}, "us_pr": {}, "roc": {}}
    gen_curves: dict[str, dict] = {"os_pr": {}, "us_pr": {}}

    def figure(path: Path) -> None:
        report["figures"].append(str(path.relative_to(out)))

    for name in conf.descriptors:
        phi, sigma, source = None, None, None
        if conf.grid_search:
            grid = run_grid(runner, name)
            report["grid"].append(grid)
            if conf.phi is None and conf.sigma is None:
                phi, sigma = grid["chosen"]["phi"], grid["chosen"]["sigma"]
                source = f"grid search on the {conf.grid_split} split (mAP {grid['best_scoring'].upper()})"
        if conf.grid_only:
            continue
        if not conf.generalisation_only:
            setup = _setup(name, conf, phi, sigma, source)
            _main_experiment(runner, report, setup, test_surfaces, train_items, main_curves, figures_dir, figure)
        if conf.generalisation:
            _generalisation(runner, report, name, gen_curves, phi, sigma, source)

    for kind, fn in (("os_pr", plots.plot_os_pr), ("us_pr", plots.plot_us_pr), ("roc", plots.plot_roc)):
        if main_curves[kind]:
            figure(fn(main_curves[kind], figures_dir / f"{kind}.png",
                      title=f"{kind.upper().replace('_', '-')}, {conf.split} split"))
    for kind, fn in (("os_pr", plots.plot_os_pr), ("us_pr", plots.plot_us_pr)):
        if gen_curves[kind]:
            figure(fn(gen_curves[kind], figures_dir / f"generalisation_{kind}.png",
                      title=f"{kind.upper().replace('_', '-')}, across families"))
    report["timing"] = {**runner.timing, "pairs": runner.pairs,
                        "ms_per_pair": 1000.0 * runner.pair_seconds / max(runner.pairs, 1),
                        "total_s": round(time.perf_counter() - started, 2)}
    path = out / "report.json"
    path.write_text(json.dumps(report, indent=1, default=_json_default))
    write_markdown(report, out / "report.md")
    return path


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def _names(text: str, allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    names = tuple(n.strip().lower() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in allowed]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"{what}: expected a comma list of {', '.join(allowed)}, got {text!r}")
    return names


def _numbers(text: str, kind=float) -> tuple:
    try:
        return tuple(kind(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma list of numbers, got {text!r}") from None


def _family_weights(text: str) -> tuple[str, Path]:
    family, sep, folder = text.partition("=")
    if not sep or not family or not folder:
        raise argparse.ArgumentTypeError(f"expected FAMILY=DIR, got {text!r}")
    return family, Path(folder)


def _distractors_arg(text: str) -> int | str:
    if text == "sweep":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--distractors takes a count or 'sweep', got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"--distractors must be >= 0, got {value}")
    return value


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="barkid eval", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data", metavar="DATA", type=Path,
                        help="crop folder tree <surface_id>/*.jpg, a `barkid align` output, or a `barkid synth` folder")
    parser.add_argument("--descriptor", default="sift", type=lambda t: _names(t, DESCRIPTORS, "--descriptor"),
                        help="comma list of sift, rootsift, deepbark, squeezebark (default sift)")
    parser.add_argument("--scoring", default="bow,lr,gv", type=lambda t: _names(t, SCORINGS, "--scoring"),
                        help="comma list of bow, lr, gv (default all)")
    parser.add_argument("--split", default="test", help="split whose photos are the queries (default test)")
    parser.add_argument("--train-split", default="train", help="split the vocabulary is trained on (default train)")
    parser.add_argument("--distractors", default=0, type=_distractors_arg,
                        help="distractors added to the database, or 'sweep' for Table 3.6 (default 0)")
    parser.add_argument("--sweep-levels", default=",".join(map(str, SWEEP_LEVELS)),
                        type=lambda t: _numbers(t, int), help="distractor counts of the sweep")
    parser.add_argument("--sweep-budget", type=float, default=None, metavar="SECONDS",
                        help="stop adding LR/GV distractor levels after this many seconds per descriptor")
    parser.add_argument("--vocabulary", type=Path, default=None, help="use this vocabulary .npz (one descriptor)")
    parser.add_argument("--k", type=int, default=1000, help="vocabulary size (default 1000)")
    parser.add_argument("--out", type=Path, default=Path("eval-report"), help="output folder (default eval-report)")
    parser.add_argument("--phi", type=float, default=None, help="downsize factor φ for every descriptor")
    parser.add_argument("--sigma", type=float, default=None, help="blur σ before detection for every descriptor")
    parser.add_argument("--contrast-threshold", type=float, default=None,
                        help="SIFT's DoG contrast threshold for every descriptor (default: preset)")
    parser.add_argument("--patch-mode", choices=("oriented", "thesis"), default=None)
    parser.add_argument("--grid-search", action="store_true", help="choose φ, σ on the validation split first")
    parser.add_argument("--grid-phi", default=",".join(map(str, GRID_PHIS)), type=_numbers)
    parser.add_argument("--grid-sigma", default=",".join(map(str, GRID_SIGMAS)), type=_numbers)
    parser.add_argument("--grid-queries", type=int, default=36)
    parser.add_argument("--grid-split", default="validation", help="split of the grid search (default validation)")
    parser.add_argument("--grid-only", action="store_true", help="only the grid search (with --grid-search)")
    parser.add_argument("--generalisation", action="store_true", help="also the per-family experiment (Table 3.5)")
    parser.add_argument("--generalisation-only", action="store_true",
                        help="only the per-family experiment (with --generalisation)")
    parser.add_argument("--family-weights", nargs="+", default=None, metavar="FAMILY=DIR", type=_family_weights,
                        help="for --generalisation of a learned descriptor: the export of a model trained "
                             "on FAMILY alone, per source family")
    parser.add_argument("--max-surfaces", type=int, default=None, help="use at most this many query surfaces")
    parser.add_argument("--generalisation-max-surfaces", type=int, default=None,
                        help="query surfaces per direction of --generalisation (default: --max-surfaces)")
    parser.add_argument("--precision", choices=("int8", "fp32"), default="int8")
    parser.add_argument("--weights-dir", type=Path, default=None, help="folder of the ONNX descriptor weights")
    parser.add_argument("--cache", type=Path, default=None, help="signature cache folder (default OUT/cache)")
    parser.add_argument("--gv-many-to-one", action="store_true",
                        help="GV on the thesis's many-to-one putative matches (default: mutual matches)")
    parser.add_argument("--gv-alpha", type=int, default=EvalConf.gv_alpha,
                        help=f"GV spatial neighbours α (default {EvalConf.gv_alpha}, the thesis)")
    parser.add_argument("--gv-rho", type=float, default=EvalConf.gv_rho,
                        help=f"GV share of consistent neighbours ρ (default {EvalConf.gv_rho}, the thesis)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    try:
        sweep = args.distractors == "sweep"
        conf = EvalConf(
            descriptors=args.descriptor, scorings=args.scoring, split=args.split, train_split=args.train_split,
            distractors=0 if sweep else args.distractors, sweep=sweep, sweep_levels=args.sweep_levels,
            sweep_budget_s=args.sweep_budget, vocabulary=args.vocabulary, k=args.k, phi=args.phi,
            sigma=args.sigma, contrast_threshold=args.contrast_threshold, patch_mode=args.patch_mode, grid_search=args.grid_search,
            grid_phis=args.grid_phi, grid_sigmas=args.grid_sigma, grid_queries=args.grid_queries,
            grid_split=args.grid_split,
            grid_only=args.grid_only, generalisation=args.generalisation,
            generalisation_only=args.generalisation_only,
            family_weights=dict(args.family_weights) if args.family_weights else None,
            max_surfaces=args.max_surfaces,
            generalisation_max_surfaces=args.generalisation_max_surfaces, precision=args.precision,
            weights_dir=args.weights_dir, cache_dir=args.cache, gv_one_to_one=not args.gv_many_to_one,
            gv_alpha=args.gv_alpha, gv_rho=args.gv_rho,
            seed=args.seed, progress=not args.quiet)
        if args.phi is not None or args.sigma is not None or args.contrast_threshold is not None:
            for name in conf.descriptors:  # fail before any work on a bad value
                preset(name, phi=args.phi, sigma=args.sigma, contrast_threshold=args.contrast_threshold)
        if not args.data.exists():
            raise ValueError(f"{args.data} does not exist")
        command = "barkid eval " + " ".join(argv)
        path = main(conf, args.data, args.out, command=command)
    except BackendUnavailable as error:
        print(f"barkid eval: {error}", file=sys.stderr)
        return 3
    except (ValueError, DatasetError) as error:
        print(f"barkid eval: {error}", file=sys.stderr)
        return 2
    print(Path(path).with_suffix(".md").read_text())
    print(f"report: {path} and {Path(path).with_suffix('.md')}")
    return 0


