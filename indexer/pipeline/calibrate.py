"""`barkid calibrate`: the novel-surface threshold on the GV score, and the tree margin.

A query is called *known* when its best tree's GV score (verified matches) is ≥ threshold.
Given the best scores of known positives (held-out photos of enrolled surfaces) and of known
negatives (photos of never-enrolled surfaces, distractors), the threshold keeps the false-accept
rate (negatives called known) at or below the target (default 1 %), in the middle of the gap
that the target leaves (see `threshold_from_scores`).
With few negatives the rate is only known coarsely (1 % needs ≥ 100 negatives to mean more than
"none seen"): the counts are stored and printed with it. It is stored in the settings table (``threshold``) with the rates it achieves
(``threshold_calibration``), and every identification reports which threshold it used.

A known query names one tree only when the best tree leads the second-best other tree by at
least the minimum margin (`margin_from_scores`): how far a genuine match leads over an unrelated
tree (the positives) against the gap that chance leaves between two unrelated trees (the
negatives), fitted like the threshold at the same target rate and stored in the same record
(``min_margin``). Below it the answer is ambiguous (docs/method.md, the decision).

    barkid calibrate --positives DIR [DIR ...] --negatives DIR [DIR ...] [--target-far 0.01]
                     [--database-url URL] [--data-dir DIR] [--descriptor auto|sift|...] [--dry-run]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from indexer.core.files import write_durable
from indexer.core.naming import is_photo
from indexer.pipeline.cli_common import add_common_arguments, open_store
from indexer.pipeline.evaluation.retrieval_metrics import choose_threshold
from indexer.serving.companion import CompanionSettings, companion_plan_of
from indexer.serving.defaults import GV_ALPHA, GV_RHO, GV_SIMILARITY_TOLERANCE, QUERY_MAX_SIDE, SURFACE_PHOTOS
from indexer.serving.errors import NotReady
from indexer.serving.identifier import Identifier, open_identifier
from indexer.serving.thresholds import save_threshold
from indexer.store.database import Store
from models.held_out import refuse_held_out

DEFAULT_TARGET_FAR = 0.01
# The source of a record made from held-out photos of enrolled and never-enrolled surfaces (this
# step, a model upgrade's); `indexer.pipeline.recalibration` writes "gallery-impostors" ones.
VALIDATION_SOURCE = "validation-set"


@dataclass(frozen=True)
class Calibration:
    """A threshold and what it achieves on the calibration scores."""

    threshold: float
    target_false_accept_rate: float
    false_accept_rate: float  # negatives with score >= threshold / negatives
    true_accept_rate: float  # positives with score >= threshold / positives
    positives: int
    negatives: int
    descriptor_model: str | None = None
    gv_alpha: int | None = None  # the GV settings the scores were made with
    gv_rho: float | None = None
    query_max_side: int | None = None  # the working size the queries were detected at (None: no limit)
    surface_photos: int | None = None  # the tree score: its best surface's best that many photos (None: 1)
    similarity_tolerance: float | None = None  # the similarity check after GV (None: GV's count alone)
    prefilter: str | None = None  # the pre-filter whose vote check scored the queries (None: bow)
    vote_space: str | None = None  # the space its votes searched (`vote_index.vote_space`; None: no votes)
    check_model: str | None = None  # the similarity check's transform (None: similarity)
    companion: dict | None = None  # a fusion companion's limits (`CompanionPlan.record`; None: the full one)
    gallery_images: int | None = None  # photos enrolled when calibrated: chance scores grow with the gallery
    # The tree margin (best − second-best other tree's score) that names one tree, and its rates:
    # accepted positives whose margin reaches it / accepted positives; negatives whose gap does.
    min_margin: float | None = None
    margin_decided_rate: float | None = None
    margin_false_decided_rate: float | None = None
    margin_positives: int | None = None
    source: str | None = None  # VALIDATION_SOURCE here (None: a record made before sources were kept)
    # The positives' two best tree scores (p, 2): the gallery's recalibration places its threshold
    # against them (docs/decisions/gallery-recalibration.md).
    positive_scores: list[list[float]] | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def threshold_from_scores(positive_scores: np.ndarray, negative_scores: np.ndarray,
                          target_far: float = DEFAULT_TARGET_FAR) -> Calibration:
    """A threshold whose false-accept rate on `negative_scores` (n,) is ≤ target_far.

    With a = ⌊target·n⌋ negatives allowed at or above it, the (a+1)-th highest negative r must be
    rejected; every threshold in (r, p] accepts the same calibration photos, p being the lowest
    positive above r. The one returned is their geometric middle, ⌈√((r + 1)·p)⌉ for integer GV
    scores (√(r·p) for real ones), clamped into (r, p]: GV scores of unrelated photos are small
    counts with a light tail while those of known surfaces spread over a wide range, so the
    geometric middle leaves a margin on both sides; calibration sets are small, and the lowest
    threshold (r + 1) would put a new negative just above the highest one seen straight into
    "known", the highest (p, `indexer.pipeline.evaluation.retrieval_metrics.choose_threshold`) a new photo of a known surface
    just below the weakest one seen into "novel". No positive above r: r + 1 (just above r).
    positive_scores (p,), negative_scores (n,): best GV score of each calibration query. Raises
    ValueError on empty sets, NaN or a rate outside [0, 1].
    """
    pos = np.asarray(positive_scores, np.float64).ravel()
    neg = np.asarray(negative_scores, np.float64).ravel()
    choose_threshold(pos, neg, target_far)  # the shared argument checks (empty, NaN, rate)
    allowed = int(np.floor(float(target_far) * len(neg) + 1e-9))
    integer = bool(np.all(pos == np.round(pos)) and np.all(neg == np.round(neg)))
    if allowed >= len(neg):
        threshold = float(min(pos.min(), neg.min()))
    else:
        rejected = float(np.sort(neg)[::-1][allowed])  # the highest negative that must be rejected
        lowest = rejected + 1.0 if integer else float(np.nextafter(rejected, np.inf))
        above = pos[pos > rejected]
        if len(above) == 0:
            threshold = lowest
        else:
            p = float(above.min())
            middle = math.sqrt(max(lowest, 0.0) * p) if integer else math.sqrt(max(rejected, 0.0) * p)
            threshold = float(math.ceil(middle)) if integer else middle
            threshold = min(max(threshold, lowest), p)
    return Calibration(threshold=threshold, target_false_accept_rate=float(target_far),
                       false_accept_rate=float(np.mean(neg >= threshold)),
                       true_accept_rate=float(np.mean(pos >= threshold)),
                       positives=int(len(pos)), negatives=int(len(neg)))


def margin_from_scores(positive_scores: np.ndarray, negative_scores: np.ndarray, threshold: float,
                       target_rate: float = DEFAULT_TARGET_FAR) -> dict[str, Any]:
    """The minimum tree margin, from the two best tree scores of each calibration query:
    positive_scores, negative_scores (n, 2) float64 (best, second-best other tree; 0 when there is
    none).

    The margins of accepted positives (best ≥ `threshold`; all positives when none is) are the
    leads of genuine matches; the negatives' best-minus-second gaps are what two unrelated trees
    differ by. `threshold_from_scores` places the margin between them so that at most
    `target_rate` of the negative gaps reach it. Returns the `Calibration` margin fields."""
    pos = np.asarray(positive_scores, np.float64).reshape(-1, 2)
    neg = np.asarray(negative_scores, np.float64).reshape(-1, 2)
    accepted = pos[pos[:, 0] >= threshold]
    genuine = (accepted if len(accepted) else pos)
    genuine_margins = genuine[:, 0] - genuine[:, 1]
    chance_gaps = neg[:, 0] - neg[:, 1]
    fit = threshold_from_scores(genuine_margins, chance_gaps, target_rate)
    return {"min_margin": fit.threshold, "margin_decided_rate": fit.true_accept_rate,
            "margin_false_decided_rate": fit.false_accept_rate, "margin_positives": int(len(genuine))}


def store_calibration(store: Store, calibration: Calibration) -> None:
    """Write the threshold and its rates to the settings table (one transaction), where
    `serving.thresholds` reads them."""
    save_threshold(store, calibration.threshold,
                   calibration.to_dict() | {"time": datetime.now(UTC).isoformat(timespec="seconds")})


def best_scores(identifier: Identifier, photos: list[Path], *, progress: bool = True,
                desc: str = "calibrate") -> np.ndarray:
    """GV scores of each photo's best tree and second-best other tree (n, 2) float64 (0 where
    there is no such tree).

    The photo alone, as the service receives it (no bark mask, no location)."""
    scores = []
    for photo in tqdm(photos, desc=desc, unit="photo", disable=not progress):
        result = identifier.identify(Path(photo).read_bytes(), name=Path(photo).name, log=False, top_k=2)
        top = [c.score for c in result.candidates[:2]]
        scores.append(top + [0] * (2 - len(top)))
    return np.asarray(scores, np.float64).reshape(-1, 2)


def calibrate(identifier: Identifier, positives: list[Path], negatives: list[Path],
              target_far: float = DEFAULT_TARGET_FAR, *, store: bool = True,
              progress: bool = True) -> Calibration:
    """Identify each photo (no log, no geographic filter), take its two best trees' scores, pick
    the threshold and the minimum tree margin.

    positives: held-out photos of enrolled surfaces; negatives: photos of surfaces never enrolled.
    With `store`, the threshold is written to the identifier's database. A vote index being built
    is waited for (`VotePrefilter.wait_built`): the record names the votes, so their candidates score it.
    """
    if not positives or not negatives:
        raise ValueError(f"calibration needs positives and negatives, got {len(positives)} and {len(negatives)}")
    if identifier.votes is not None:
        identifier.votes.wait_built()
    pos = best_scores(identifier, positives, progress=progress, desc="positives")
    neg = best_scores(identifier, negatives, progress=progress, desc="negatives")
    calibration = threshold_from_scores(pos[:, 0], neg[:, 0], target_far)
    margin = margin_from_scores(pos, neg, calibration.threshold, target_far)
    calibration = Calibration(**(calibration.to_dict() | margin | {"descriptor_model": identifier.scoring_model,
                                                                   "gv_alpha": identifier.gv_alpha,
                                                                   "gv_rho": identifier.gv_rho,
                                                                   "query_max_side": identifier.query_conf.max_side,
                                                                   "surface_photos": SURFACE_PHOTOS,
                                                                   "similarity_tolerance": identifier.similarity_tolerance,
                                                                   "prefilter": identifier.prefilter,
                                                                   "vote_space": identifier.vote_space,
                                                                   "check_model": identifier.check_model,
                                                                   "companion": identifier.companion_record(),
                                                                   "gallery_images": identifier.index.ntotal,
                                                                   "source": VALIDATION_SOURCE,
                                                                   "positive_scores": pos.tolist()}))
    if store:
        store_calibration(identifier.store, calibration)
    return calibration


def photo_files(paths: list[Path]) -> list[Path]:
    """Photos under `paths` (files, or folders searched recursively), masks and hidden files left
    out, sorted."""
    out: list[Path] = []
    for path in paths:
        path = Path(path)
        if path.is_file():
            out.append(path)
        elif path.is_dir():
            out.extend(p for p in sorted(path.rglob("*")) if p.is_file() and is_photo(p))
        else:
            raise FileNotFoundError(f"no such file or folder: {path}")
    return out


def main(conf: dict[str, Any], inputs: dict[str, Path], out: Path) -> Path:
    """Step form: conf {target_far, descriptor, precision, database_url, data_dir, weights_dir,
    gv_alpha, gv_rho, similarity_tolerance (None: off)}, inputs {"positives": path, "negatives": path}; writes and returns
    out/calibration.json."""
    refuse_held_out([Path(inputs["positives"]), Path(inputs["negatives"])], "calibration",
                    bool(conf.get("allow_held_out")))
    store = open_store(conf.get("database_url"), conf.get("data_dir"))
    try:
        identifier = open_identifier(store, conf.get("descriptor", "auto"), conf.get("precision", "int8"),
                                     conf.get("weights_dir"), gv_alpha=int(conf.get("gv_alpha", GV_ALPHA)),
                                     gv_rho=float(conf.get("gv_rho", GV_RHO)),
                                     query_max_side=conf.get("query_max_side", QUERY_MAX_SIDE),
                                     similarity_tolerance=conf.get("similarity_tolerance", GV_SIMILARITY_TOLERANCE))
        calibration = calibrate(identifier, photo_files([Path(inputs["positives"])]),
                                photo_files([Path(inputs["negatives"])]),
                                float(conf.get("target_far", DEFAULT_TARGET_FAR)),
                                store=not conf.get("dry_run", False))
    finally:
        store.dispose()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    target = out / "calibration.json"
    write_durable(target, json.dumps(calibration.to_dict(), indent=2).encode())
    return target


def cli(argv: list[str], settings: CompanionSettings | None = None) -> int:
    """`barkid calibrate`; `settings`: the service's settings object (its companion plan is scored)."""
    parser = argparse.ArgumentParser(prog="barkid calibrate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--positives", nargs="+", type=Path, required=True,
                        help="held-out photos (files or folders) of surfaces that are enrolled")
    parser.add_argument("--negatives", nargs="+", type=Path, required=True,
                        help="photos (files or folders) of surfaces that are not enrolled")
    parser.add_argument("--target-far", type=float, default=DEFAULT_TARGET_FAR,
                        help="largest share of negatives called known (default 0.01)")
    parser.add_argument("--dry-run", action="store_true", help="print the threshold, do not store it")
    parser.add_argument("--allow-held-out", action="store_true",
                        help="calibrate on photos of a held-out generator's forest (refused otherwise)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    add_common_arguments(parser)  # with --gv-alpha / --gv-rho / --similarity-tolerance / --query-max-side
    args = parser.parse_args(argv)
    if not 0.0 <= args.target_far <= 1.0:
        parser.error(f"--target-far must be in [0, 1], got {args.target_far}")
    try:
        positives, negatives = photo_files(args.positives), photo_files(args.negatives)
        refuse_held_out([*args.positives, *args.negatives], "calibration", args.allow_held_out)
    except (FileNotFoundError, ValueError) as error:
        parser.error(str(error))
    if not positives or not negatives:
        parser.error(f"found {len(positives)} positive and {len(negatives)} negative photos; need both")
    store = open_store(args.database_url, args.data_dir)
    try:
        identifier = open_identifier(store, args.descriptor, args.precision, args.weights_dir,
                                     gv_alpha=args.gv_alpha, gv_rho=args.gv_rho,
                                     query_max_side=args.query_max_side,
                                     similarity_tolerance=args.similarity_tolerance, prefilter=args.prefilter,
                                     companion_plan=companion_plan_of(settings))
        calibration = calibrate(identifier, positives, negatives, args.target_far, store=not args.dry_run)
    except NotReady as error:
        print(f"barkid calibrate: {error}", file=sys.stderr)
        return 1
    finally:
        store.dispose()
    if args.json:
        print(json.dumps(calibration.to_dict(), indent=2))
    else:
        print(f"threshold {calibration.threshold:g} (GV score): false-accept rate "
              f"{calibration.false_accept_rate:.2%} on {calibration.negatives} negatives "
              f"(target {calibration.target_false_accept_rate:.2%}), true-accept rate "
              f"{calibration.true_accept_rate:.2%} on {calibration.positives} positives; "
              f"tree margin {calibration.min_margin:g}: {calibration.margin_decided_rate:.2%} of "
              f"{calibration.margin_positives} accepted positives name one tree, "
              f"{calibration.margin_false_decided_rate:.2%} of the negatives' gaps reach it"
              + ("" if args.dry_run else "; stored"))
    return 0


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
