"""The retrieval runs of `barkid eval`: signatures, vocabularies and LR / GV scores (cached on
disk), and the experiments built from them — queries against a database with distractors
(Tables 3.4, 3.6, 3.5) and the φ × σ grid search (Table 3.1).

Everything goes through the same `indexer.core.signatures` / `indexer.core.matching` code as the
service. Scores: BoW = -||b_q - b_i||², LR and GV = number of accepted matches.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from indexer.core import matching
from indexer.core.files import write_durable
from indexer.core.signatures import (
    PRESET_SOURCES,
    DescriptorBackend,
    Signature,
    SignatureConf,
    compute_signatures,
    make_backend,
    preset,
)
from indexer.core.vocabulary import Vocabulary, train_vocabulary
from indexer.pipeline.evaluation import retrieval_metrics
from indexer.pipeline.evaluation.conf import EvalConf
from indexer.pipeline.evaluation.datasets import EvalDataset, EvalItem
from indexer.serving.blas import BlasLimit

CURVE_POINTS = 101  # US-PR / ROC points kept in the JSON report


def _gv(q: Signature, d: Signature, conf: EvalConf, table: matching.MatchTable, nb_q: np.ndarray,
        nb_d: np.ndarray, mutual_wanted: bool = True) -> tuple[matching.MatchSet, np.ndarray, np.ndarray | None]:
    """GV of one pair as `conf` scores it: (the scored matches, GV's pairs (M, 2), the mutual
    pairs (P, 2), or None when neither the check nor `mutual_wanted` needs them); with
    `conf.similarity_tolerance` the scored matches are those the similarity check keeps, as the
    service counts them."""
    gv = matching.geometric_verification(q.keypoints, q.descriptors, d.keypoints, d.descriptors, conf.gv_alpha,
                                         conf.gv_rho, conf.gv_one_to_one, table=table, neighbours_q=nb_q,
                                         neighbours_db=nb_d)
    if conf.similarity_tolerance is None and not mutual_wanted:
        return gv, gv.pairs, None
    mutual = matching.putative_matches(q.descriptors, d.descriptors, conf.gv_one_to_one, table=table).pairs
    if conf.similarity_tolerance is None:
        return gv, gv.pairs, mutual
    return (matching.similarity_check(q.keypoints, d.keypoints, gv.pairs, mutual, conf.similarity_tolerance),
            gv.pairs, mutual)


def _service_gv(conf: EvalConf, wanted: tuple[str, ...]) -> bool:
    """Whether a row of GV is scored by the service's batched GV (`_gv_row`): one-to-one GV
    without LR (LR needs each pair's second neighbour, which the batched pass does not keep)."""
    return conf.gv_one_to_one and "lr" not in wanted


def _gv_row(q: Signature, nb_q: np.ndarray, database: list[Signature], columns: list[int], conf: EvalConf,
            nb) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """GV of one query against database[columns] in one vectorised pass, as the service reranks
    its candidates (`matching.batched_geometric_verification`, one-to-one): per column GV's
    pairs (M, 2) and the mutual nearest-neighbour pairs (P, 2) they were verified from."""
    mutual: list[np.ndarray] = []
    verified = matching.batched_geometric_verification(
        q.keypoints, q.descriptors, nb_q, [(database[c].descriptors, nb(database[c])) for c in columns],
        conf.gv_alpha, conf.gv_rho, putative=mutual)
    return verified, mutual


def _checked_score(q: Signature, d: Signature, verified: np.ndarray, mutual: np.ndarray, conf: EvalConf) -> int:
    """GV's count, or with `conf.similarity_tolerance` the similarity check's, as the service scores."""
    if conf.similarity_tolerance is None:
        return len(verified)
    return matching.similarity_check(q.keypoints, d.keypoints, verified, mutual, conf.similarity_tolerance).score


def _neighbour_cache(conf: EvalConf, neighbours: dict[int, np.ndarray] | None):
    """`nb(signature)`: its spatial neighbours (N, α), computed once per photo (keyed by id())."""
    cache = neighbours if neighbours is not None else {}

    def nb(sig: Signature) -> np.ndarray:
        if id(sig) not in cache:
            cache[id(sig)] = matching.spatial_neighbours(sig.keypoints, conf.gv_alpha)
        return cache[id(sig)]
    return nb


def score_block(queries: Sequence[list[Signature]], database: Sequence[list[Signature]],
                scorings: Sequence[tuple[str, ...]], conf: EvalConf, self_columns: np.ndarray | None = None,
                neighbours: dict[int, np.ndarray] | None = None, progress: bool = True,
                desc: str = "scoring", union: bool = False) -> list[dict[str, np.ndarray]]:
    """Scores of every query against every database signature, per descriptor and scoring: the
    one scoring path of a single descriptor and of a fusion.

    queries, database: one signature list per descriptor, photo by photo (two descriptors of the
    same keypoints for a fusion); scorings: the scorings wanted of each descriptor (may be empty).
    Returns one {scoring: (Q, n) float64} per descriptor, higher = more similar (BoW: -l2²; LR,
    GV: match counts), and with `union` a last {"union_gv": (Q, n)}: GV
    (`matching.verify_match_union`, the same α, ρ) on the union of the descriptors' mutual
    nearest-neighbour matches, or with `conf.similarity_tolerance` the similarity check on the
    union of their GV pairs, as the service fuses. self_columns (Q,): the database column of
    each query itself (-1 = none); it gets NaN. One descriptor distance table
    (`matching.match_table`) per pair serves LR, GV and the union, and the spatial neighbours of
    each photo are computed once (`neighbours`, keyed by id()). GV without LR runs a query's
    whole row in one pass, the service's (`_gv_row`).
    """
    nq, ndb = len(queries[0]), len(database[0])
    out = [{s: np.zeros((nq, ndb), np.float64) for s in wanted} for wanted in scorings]
    if union:
        out.append({"union_gv": np.zeros((nq, ndb), np.float64)})
    for side, q_sigs, d_sigs, wanted in zip(out, queries, database, scorings):
        if "bow" in wanted and nq and ndb:
            _bow_scores(q_sigs, d_sigs, side["bow"])
    pairwise = tuple(tuple(s for s in wanted if s in ("lr", "gv")) for wanted in scorings)
    if (union or any(pairwise)) and nq and ndb:
        _pairwise_scores(queries, database, pairwise, conf, self_columns, _neighbour_cache(conf, neighbours),
                         progress, desc, out, union)
    if self_columns is not None:
        rows = np.flatnonzero(np.asarray(self_columns) >= 0)
        for block in out:
            for matrix in block.values():
                matrix[rows, np.asarray(self_columns)[rows]] = np.nan
    return out


def _bow_scores(queries: list[Signature], database: list[Signature], out: np.ndarray) -> None:
    """-||b_q - b_i||² of every query (Q,) against every database BoW (n,) into `out` (Q, n)."""
    if any(s.bow is None for s in queries + database):
        raise ValueError("BoW scoring needs signatures with a BoW (no vocabulary given?)")
    bows = np.stack([s.bow for s in database])
    for row, q in enumerate(queries):
        out[row] = -matching.bow_distance(q.bow, bows)


def _pairwise_scores(queries: Sequence[list[Signature]], database: Sequence[list[Signature]],
                     pairwise: tuple[tuple[str, ...], ...], conf: EvalConf, self_columns: np.ndarray | None,
                     nb, progress: bool, desc: str, out: list[dict[str, np.ndarray]], union: bool) -> None:
    """The LR / GV (and union) rows of `score_block`, query by query: a row by the service's
    batched GV when no descriptor wants LR, else pair by pair."""
    nq, ndb = len(queries[0]), len(database[0])
    batched = all(_service_gv(conf, wanted) for wanted in pairwise)
    with BlasLimit(1).limit(), tqdm(total=nq * ndb, desc=desc, unit="pair", disable=not progress,
                                    mininterval=1.0) as bar:
        for row in range(nq):
            skip = -1 if self_columns is None else int(self_columns[row])
            # the descriptors share their keypoints: the first one's neighbours serve all of them
            nb_q = nb(queries[0][row]) if union or any("gv" in w for w in pairwise) else None
            if batched:
                _batched_row(row, skip, queries, database, pairwise, conf, nb, nb_q, out, union)
            else:
                for col in range(ndb):
                    if col != skip:
                        _pair_scores(row, col, queries, database, pairwise, conf, nb, nb_q, out, union)
            bar.update(ndb)


def _pair_scores(row: int, col: int, queries: Sequence[list[Signature]], database: Sequence[list[Signature]],
                 pairwise: tuple[tuple[str, ...], ...], conf: EvalConf, nb, nb_q: np.ndarray | None,
                 out: list[dict[str, np.ndarray]], union: bool) -> None:
    """LR / GV of one (query, database) pair of photos for each descriptor, and their union."""
    nb_d = nb(database[0][col]) if nb_q is not None else None
    putative, verified = [], []
    for side, q_sigs, d_sigs, wanted in zip(out, queries, database, pairwise):
        q, d = q_sigs[row], d_sigs[col]
        table = matching.match_table(q.descriptors, d.descriptors, second="lr" in wanted)
        if "lr" in wanted:
            side["lr"][row, col] = matching.lowe_ratio(q.descriptors, d.descriptors, conf.lr_ratio, table=table).score
        if "gv" in wanted or (union and conf.similarity_tolerance is not None):
            checked, gv_pairs, mutual = _gv(q, d, conf, table, nb_q, nb_d, mutual_wanted=union)
            if "gv" in wanted:
                side["gv"][row, col] = checked.score
            verified.append(gv_pairs)
        elif union:  # the thesis's union row needs only the mutual matches
            mutual = matching.putative_matches(q.descriptors, d.descriptors, conf.gv_one_to_one, table=table).pairs
        if union:
            putative.append(mutual)
    if union:
        out[-1]["union_gv"][row, col] = _union_score(queries[0][row], database[0][col], verified, putative,
                                                     conf, nb_q, nb_d)


def _union_score(q: Signature, d: Signature, verified: list[np.ndarray], putative: list[np.ndarray],
                 conf: EvalConf, nb_q: np.ndarray, nb_d: np.ndarray) -> int:
    """Union GV of one pair from each descriptor's GV pairs (M_i, 2) and mutual pairs (P_i, 2):
    as the service fuses (the similarity check on the GV pairs) or as the thesis does (GV on the
    union of the mutual matches)."""
    if conf.similarity_tolerance is None:
        return matching.verify_match_union(q.keypoints, d.keypoints, putative, conf.gv_alpha, conf.gv_rho,
                                           neighbours_q=nb_q, neighbours_db=nb_d).score
    return matching.similarity_check(q.keypoints, d.keypoints, np.concatenate(verified), np.concatenate(putative),
                                     conf.similarity_tolerance).score


def _batched_row(row: int, skip: int, queries: Sequence[list[Signature]], database: Sequence[list[Signature]],
                 pairwise: tuple[tuple[str, ...], ...], conf: EvalConf, nb, nb_q: np.ndarray,
                 out: list[dict[str, np.ndarray]], union: bool) -> None:
    """One query row of `score_block` by the service's batched GV (`_gv_row`), one pass per
    descriptor that is scored or enters the union."""
    columns = [c for c in range(len(database[0])) if c != skip]
    rows = [_gv_row(q_sigs[row], nb_q, d_sigs, columns, conf, nb) if union or "gv" in wanted else None
            for q_sigs, d_sigs, wanted in zip(queries, database, pairwise)]
    for side, found, q_sigs, d_sigs, wanted in zip(out, rows, queries, database, pairwise):
        if "gv" in wanted:
            for col, v, m in zip(columns, *found):
                side["gv"][row, col] = _checked_score(q_sigs[row], d_sigs[col], v, m, conf)
    if union:
        for k, col in enumerate(columns):
            out[-1]["union_gv"][row, col] = _union_score(
                queries[0][row], database[0][col], [found[0][k] for found in rows],
                [found[1][k] for found in rows], conf, nb_q, nb(database[0][col]))


def _thin(x: np.ndarray, y: np.ndarray, n: int = CURVE_POINTS) -> tuple[list, list]:
    if len(x) > n:
        keep = np.unique(np.linspace(0, len(x) - 1, n).round().astype(int))
        x, y = x[keep], y[keep]
    return [round(float(v), 5) for v in x], [None if not np.isfinite(v) else round(float(v), 5) for v in y]


def summarise_scores(scores: np.ndarray, relevant: np.ndarray) -> tuple[dict, dict]:
    """Metrics and curves of one experiment.

    scores (Q, n) float64 with NaN where a pair is not scored (the query itself); relevant (Q, n)
    bool. Returns (summary of `indexer.pipeline.evaluation.retrieval_metrics.summarise`, curves {os_pr, us_pr, roc} as lists).
    """
    valid = np.isfinite(scores)
    per_scores = [scores[q][valid[q]] for q in range(len(scores))]
    per_relevant = [relevant[q][valid[q]] for q in range(len(scores))]
    summary = retrieval_metrics.summarise(per_scores, per_relevant)
    sizes = {int(r.sum()) for r in per_relevant}
    levels = None if len(sizes) == 1 else np.linspace(0.1, 1.0, 10)
    recall, precision = retrieval_metrics.mean_os_pr_curve(per_scores, per_relevant, recall_levels=levels)
    pooled_s = np.concatenate(per_scores)
    pooled_r = np.concatenate(per_relevant)
    us_recall, us_precision, _ = retrieval_metrics.us_pr_curve(pooled_s, pooled_r)
    fpr, tpr, _ = retrieval_metrics.roc_curve(pooled_s, pooled_r)
    curves = {
        "os_pr": ([round(float(v), 5) for v in recall], [round(float(v), 5) for v in precision]),
        "us_pr": _thin(us_recall, us_precision),
        "roc": _thin(fpr, tpr),
        "relevant_scores": pooled_s[pooled_r],
        "non_relevant_scores": pooled_s[~pooled_r],
    }
    return summary, curves


@dataclass
class DescriptorSetup:
    """One descriptor as an experiment runs it: its backend, signature settings, and where those
    settings came from (preset, command line or grid search) for the report."""

    name: str
    backend: DescriptorBackend
    conf: SignatureConf
    source: str


def setup_descriptor(name: str, conf: EvalConf, phi: float | None = None, sigma: float | None = None,
                     source: str | None = None, weights_dir: Path | None = None) -> DescriptorSetup:
    """The backend and preset of descriptor `name`; φ / σ given here win over --phi / --sigma,
    which win over the preset; weights_dir (a per-family model) over --weights-dir."""
    backend = make_backend(name, conf.precision, weights_dir or conf.weights_dir,
                           patch_mode=conf.patch_mode or "oriented")
    sconf = preset(name, phi=phi if phi is not None else conf.phi,
                   sigma=sigma if sigma is not None else conf.sigma, patch_mode=conf.patch_mode,
                   contrast_threshold=conf.contrast_threshold, normalise=conf.normalise)
    if source is None:
        overridden = any(v is not None for v in (conf.phi, conf.sigma, conf.contrast_threshold, conf.normalise))
        source = ("command line --phi/--sigma/--contrast-threshold/--normalise" if overridden
                  else PRESET_SOURCES[name])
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
        """The signatures of `items` (cached per image and settings), timed per descriptor."""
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
        key = [pairwise, conf.lr_ratio, conf.gv_alpha, conf.gv_rho, conf.gv_one_to_one]
        if conf.similarity_tolerance is not None:  # keys made without the check stay as they were
            key.append(conf.similarity_tolerance)
        digest = hashlib.sha256(json.dumps(key).encode())
        digest.update(b"none" if self_columns is None else np.asarray(self_columns, np.int64).tobytes())
        for group in (queries, database):
            digest.update(f"|{len(group)}|".encode())
            for sig in group:
                digest.update(sig.descriptor_model.encode())
                digest.update(np.ascontiguousarray(sig.keypoints).tobytes())
                digest.update(np.ascontiguousarray(sig.descriptors).tobytes())
        return self.cache / "scores" / f"{digest.hexdigest()[:24]}.npz"

    @staticmethod
    def _load_scores(path: Path | None, names: tuple[str, ...]) -> dict[str, np.ndarray]:
        """The cached matrices `names` at `path`, or {} when absent or unreadable."""
        if path is None or not path.is_file():
            return {}
        try:
            with np.load(path, allow_pickle=False) as data:
                return {s: data[s] for s in names}
        except (OSError, KeyError, ValueError):
            return {}

    @staticmethod
    def _save_scores(path: Path, scores: dict[str, np.ndarray]) -> None:
        scores_file = io.BytesIO()
        np.savez(scores_file, **scores)
        write_durable(path, scores_file.getvalue())  # creates the folder

    def _count_pairs(self, n_queries: int, n_database: int, self_columns: np.ndarray | None, seconds: float) -> None:
        self.pairs += n_queries * n_database - (0 if self_columns is None else n_queries)
        self.pair_seconds += seconds

    def score(self, queries: list[Signature], database: list[Signature], scorings: tuple[str, ...],
              self_columns: np.ndarray | None = None, neighbours: dict[int, np.ndarray] | None = None,
              desc: str = "scoring") -> dict[str, np.ndarray]:
        """`score_block`, with the LR / GV matrices cached on disk (they are the slow part), so a
        rerun, or a run stopped half-way, does not score the same pairs again."""
        started = time.perf_counter()
        pairwise = tuple(s for s in scorings if s != "bow")
        path = self._scores_path(queries, database, pairwise, self_columns) if pairwise else None
        cached = self._load_scores(path, pairwise)
        todo = tuple(s for s in scorings if s not in cached)
        result = score_block((queries,), (database,), (todo,), self.conf, self_columns, neighbours,
                             self.conf.progress, desc)[0] if todo else {}
        elapsed = time.perf_counter() - started
        if path is not None and not cached:
            self._count_pairs(len(queries), len(database), self_columns, elapsed)
            self._save_scores(path, {s: result[s] for s in pairwise})
        result.update(cached)
        self._tick("scoring", elapsed)
        return result

    def fused_scores(self, queries: tuple[list[Signature], list[Signature]],
                     database: tuple[list[Signature], list[Signature]], self_columns: np.ndarray | None = None,
                     neighbours: dict[int, np.ndarray] | None = None,
                     desc: str = "fused scoring") -> dict[str, dict[str, np.ndarray]]:
        """`score_block` of two descriptors and their union, with its caches: A's and B's LR / GV matrices go to the same files
        `score` reads (so the per-descriptor runs after it find them), union GV to its own; only
        what is missing is scored, in one pass. Returns {"a": {...}, "b": {...}, "union": {"union_gv"}}."""
        started = time.perf_counter()
        pairwise = tuple(s for s in self.conf.scorings if s != "bow")
        paths = {"a": self._scores_path(queries[0], database[0], pairwise, self_columns),
                 "b": self._scores_path(queries[1], database[1], pairwise, self_columns),
                 "union": self._scores_path(queries[0] + queries[1], database[0] + database[1],
                                            ("union_gv",), self_columns)}
        names = {"a": pairwise, "b": pairwise, "union": ("union_gv",)}
        cached = {side: self._load_scores(path, names[side]) for side, path in paths.items()}
        if all(cached.values()):
            return cached
        wanted = tuple(() if cached[side] else pairwise for side in "ab")
        a, b, fused = score_block(queries, database, wanted, self.conf, self_columns, neighbours,
                                  self.conf.progress, desc, union=True)
        result = {"a": a, "b": b, "union": fused}
        elapsed = time.perf_counter() - started
        self._count_pairs(len(queries[0]), len(database[0]), self_columns, elapsed)
        for side, path in paths.items():
            if cached[side]:
                result[side] = cached[side]
            else:
                self._save_scores(path, result[side])
        self._tick("scoring", elapsed)
        return result


def _with_bow(sigs: list[Signature], vocabulary: Vocabulary | None) -> list[Signature]:
    if vocabulary is not None:
        for s in sigs:
            s.bow = vocabulary.bow(s.descriptors, descriptor_model=s.descriptor_model)
    return sigs


def limit_surfaces(dataset: EvalDataset, surfaces: list[str], limit: int | None, seed: int) -> list[str]:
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


def relevance(query_items: list[EvalItem], db_items: list[EvalItem]) -> np.ndarray:
    """(Q, n) bool: query photo q and database photo i show the same surface (a distractor none)."""
    q = np.array([i.surface_id for i in query_items], object)
    d = np.array([i.surface_id if not i.is_distractor else "\0distractor" for i in db_items], object)
    return q[:, None] == d[None, :]


def check_queries(query_items: list[EvalItem], what: str) -> None:
    """Every surface among `query_items` has another photo to find, and there are two surfaces."""
    counts: dict[str, int] = {}
    for item in query_items:
        counts[item.surface_id] = counts.get(item.surface_id, 0) + 1
    lonely = [s for s, n in counts.items() if n < 2]
    if lonely:
        raise ValueError(f"{what}: surfaces with a single photo have no relevant photo to find: {lonely[:5]}")
    if len(counts) < 2:
        raise ValueError(f"{what}: needs at least two surfaces, got {len(counts)}")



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
    check_queries(query_items, label)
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
    relevant = relevance(query_items, query_items + distractor_items)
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
    check_queries(items, f"grid search ({conf.grid_split} split)")
    rng = np.random.default_rng(conf.seed)
    n_queries = min(conf.grid_queries, len(items))
    query_rows = np.sort(rng.choice(len(items), n_queries, replace=False))
    query_items = [items[i] for i in query_rows]
    relevant = relevance(query_items, items)
    scorings = ("gv", "lr")
    cells = []
    for phi in conf.grid_phis:
        for sigma in conf.grid_sigmas:
            setup = setup_descriptor(name, conf, phi=phi, sigma=sigma, source="grid search")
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
