"""Command-line arguments of `barkid eval` and the `EvalConf` they make."""

from __future__ import annotations

import argparse
from pathlib import Path

from indexer.core.signatures import DESCRIPTORS, preset
from indexer.pipeline.evaluation.conf import GRID_PHIS, GRID_SIGMAS, SCORINGS, SWEEP_LEVELS, EvalConf
from indexer.serving.defaults import GV_SIMILARITY_TOLERANCE


def _names(text: str, allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    names = tuple(n.strip().lower() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in allowed]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"{what}: expected a comma list of {', '.join(allowed)}, got {text!r}")
    return names


def _numbers(text: str, kind: type[int] | type[float] = float) -> tuple[float, ...]:
    try:
        return tuple(kind(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma list of numbers, got {text!r}") from None


def _family_weights(text: str) -> tuple[str, Path]:
    family, sep, folder = text.partition("=")
    if not sep or not family or not folder:
        raise argparse.ArgumentTypeError(f"expected FAMILY=DIR, got {text!r}")
    return family, Path(folder)


def _fusion_arg(text: str) -> tuple[str, ...]:
    names = tuple(n.strip().lower() for n in text.split("+"))
    if any(n not in DESCRIPTORS for n in names):
        raise argparse.ArgumentTypeError(f"--fusion: expected A+B of {', '.join(DESCRIPTORS)}, got {text!r}")
    return names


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


def build_parser(description: str) -> argparse.ArgumentParser:
    """The options of `barkid eval`; description: the help text's first paragraph."""
    parser = argparse.ArgumentParser(prog="barkid eval", description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data", metavar="DATA", type=Path,
                        help="crop folder tree <surface_id>/*.jpg, a `barkid align` output, or a `barkid synth` folder")
    parser.add_argument("--descriptor", default="sift", type=lambda t: _names(t, DESCRIPTORS, "--descriptor"),
                        help="comma list of sift, rootsift, sift-chroma, deepbark, squeezebark (default sift); offline peers "
                             "pretrained on real photos (the `train` extra): disk, aliked (their own keypoints), "
                             "disk-sift, aliked-sift (their descriptors at SIFT's keypoints)")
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
    parser.add_argument("--normalise", default=None, metavar="SPEC",
                        help="illumination normalisation before detection for every descriptor, e.g. "
                             "clahe:2:8 (default: preset)")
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
    parser.add_argument("--fusion", type=_fusion_arg, default=None, metavar="A+B",
                        help="also fuse the GV of two descriptors of the same keypoints (both in --descriptor): "
                             "union GV, sum GV, calibrated GV")
    parser.add_argument("--calibration-split", default="validation",
                        help="split the --fusion calibrators are fit on (default validation)")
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
    parser.add_argument("--similarity-tolerance", type=float, default=None, metavar="T",
                        help="after GV, score the mutual matches one similarity transform explains within T · "
                        f"the keypoints' extent, as the service does (its default {GV_SIMILARITY_TOLERANCE:g}); "
                        "a fusion's union GV row is then the service's score (default: the thesis's GV count)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def conf_from_args(args: argparse.Namespace) -> EvalConf:
    """The `EvalConf` of parsed options. Raises ValueError for a combination `EvalConf` refuses or
    a φ / σ / contrast threshold no preset takes, before any work is done."""
    sweep = args.distractors == "sweep"
    conf = EvalConf(
        descriptors=args.descriptor, scorings=args.scoring, split=args.split, train_split=args.train_split,
        distractors=0 if sweep else args.distractors, sweep=sweep, sweep_levels=args.sweep_levels,
        sweep_budget_s=args.sweep_budget, vocabulary=args.vocabulary, k=args.k, phi=args.phi,
        sigma=args.sigma, contrast_threshold=args.contrast_threshold, normalise=args.normalise,
        patch_mode=args.patch_mode,
        grid_search=args.grid_search,
        grid_phis=args.grid_phi, grid_sigmas=args.grid_sigma, grid_queries=args.grid_queries,
        grid_split=args.grid_split,
        grid_only=args.grid_only, generalisation=args.generalisation,
        generalisation_only=args.generalisation_only,
        family_weights=dict(args.family_weights) if args.family_weights else None,
        max_surfaces=args.max_surfaces, fusion=args.fusion, calibration_split=args.calibration_split,
        generalisation_max_surfaces=args.generalisation_max_surfaces, precision=args.precision,
        weights_dir=args.weights_dir, cache_dir=args.cache, gv_one_to_one=not args.gv_many_to_one,
        gv_alpha=args.gv_alpha, gv_rho=args.gv_rho, similarity_tolerance=args.similarity_tolerance,
        seed=args.seed, progress=not args.quiet)
    if any(v is not None for v in (args.phi, args.sigma, args.contrast_threshold, args.normalise)):
        for name in conf.descriptors:  # fail before any work on a bad value
            preset(name, phi=args.phi, sigma=args.sigma, contrast_threshold=args.contrast_threshold,
                   normalise=args.normalise)
    return conf
