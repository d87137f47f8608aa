"""`barkid eval DATA`: the thesis's retrieval protocol (§3.1–3.7) on any bark dataset.

    barkid eval DATA --descriptor sift,rootsift --scoring bow,lr,gv [--split test]
                     [--distractors N|sweep] [--vocabulary PATH] [--out DIR]
                     [--phi F --sigma S] [--grid-search] [--generalisation] [--fusion A+B]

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
- fusion (`--fusion sift+deepbark`, both also in --descriptor; `fusion`): two descriptors of the
  same keypoints, fused three ways beside each descriptor's own GV row — union GV (GV on the union of
  both descriptors' mutual matches), sum GV (the two GV scores added), calibrated GV (each GV score
  mapped to P(same surface) by isotonic regression fit on the --calibration-split, validation by
  default, then combined). Main experiment only, without distractors.
- grid search of φ × σ (Table 3.1): 36 random validation queries against the validation photos,
  mAP for GV and LR; the chosen values are used for the main experiment and printed as presets.

The BoW vocabulary is trained on the training split's photos (never the test photos). Signatures
are cached on disk per (image, descriptor model, settings), so a rerun skips finished work.
Scores: BoW = -||b_q - b_i||², LR and GV = number of accepted matches; ranking ties are broken
pessimistically (`indexer.pipeline.evaluation.retrieval_metrics`).

This module composes the experiments into the report (`main`) and runs the command (`cli`); the
settings are `conf.EvalConf`, the options `args`, the runs with their caches
`retrieval`, and report.json / report.md / figures `report`.
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict
from pathlib import Path

from indexer.core.signatures import LEARNED_DESCRIPTORS, BackendUnavailable, make_backend
from indexer.pipeline import align
from indexer.pipeline.evaluation.args import build_parser, conf_from_args
from indexer.pipeline.evaluation.conf import EvalConf
from indexer.pipeline.evaluation.datasets import DatasetError, EvalDataset, EvalItem, is_synth_manifest, load_dataset
from indexer.pipeline.evaluation.fusion import run_fusion
from indexer.pipeline.evaluation.report import (
    REPORT_FORMAT,
    curve_label,
    descriptor_label,
    plot_curve_figures,
    plot_histogram_figure,
    write_json,
    write_markdown,
)
from indexer.pipeline.evaluation.retrieval import (
    DescriptorSetup,
    Runner,
    limit_surfaces,
    run_grid,
    run_retrieval,
    setup_descriptor,
)


def _prepare_data(inputs: Path, out: Path, conf: EvalConf) -> Path:
    """A synth folder is aligned into OUT/aligned first (reused when already there)."""
    if is_synth_manifest(inputs) and not (inputs / "CropDataset").is_dir():
        aligned = out / "aligned"
        if not (aligned / "alignment.json").is_file():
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
    if conf.fusion is not None:
        calibration = set(dataset.split(conf.calibration_split))
        if not calibration:
            raise ValueError(f"split {conf.calibration_split!r} has no surfaces to fit the fusion calibrators on")
        if calibration & test:
            raise ValueError(f"splits {conf.split!r} and {conf.calibration_split!r} share surfaces")


def _descriptor_entry(setup: DescriptorSetup, family: str | None = None) -> dict:
    """The report's record of the model and signature settings a descriptor ran with (family: the
    source family of a per-family model)."""
    entry: dict = {"descriptor": setup.name}
    if family is not None:
        entry["family"] = family
    entry.update({"model_id": setup.backend.model_id, "signature_conf": asdict(setup.conf),
                  "source": setup.source})
    return entry


def _main_experiment(runner: Runner, report: dict, setup: DescriptorSetup, test_surfaces: list[str],
                     train_items: list[EvalItem], main_curves: dict, figures_dir: Path) -> list[Path]:
    """Table 3.4 (and, with --distractors sweep, Table 3.6) for one descriptor, into `report`;
    its curves into `main_curves` ({kind: {label: (x, y)}}). Returns the figures it drew."""
    conf, name = runner.conf, setup.name
    levels = list(conf.sweep_levels) if conf.sweep else [conf.distractors]
    result = run_retrieval(runner, setup, test_surfaces, train_items, levels, conf.split)
    report["descriptors"].append({**_descriptor_entry(setup), "vocabulary": result["vocabulary"],
                                  "keypoints_mean": result["keypoints_mean"],
                                  "keypoints_std": result["keypoints_std"]})
    figures = []
    first = min(result["levels"])
    for scoring, (summary, curves) in result["levels"][first].items():
        report["main"].append({"descriptor": name, "scoring": scoring, "distractors": first,
                               "summary": summary, "curves": {k: curves[k] for k in ("os_pr", "us_pr", "roc")}})
        for kind in main_curves:
            main_curves[kind][curve_label(name, scoring)] = curves[kind]
        figures.append(plot_histogram_figure(curves, figures_dir, name, scoring))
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
        figures += plot_curve_figures(sweep_curves, figures_dir, f"sweep_{name}_",
                                      lambda curve: f"{descriptor_label(name)}: {curve} with added negatives")
    return figures


def _fused_rows(report: dict, fused: dict, main_curves: dict, figures_dir: Path) -> list[Path]:
    """The fused rows (`fusion.run_fusion`) into report["main"] beside the descriptors', the
    calibration and both combinations into report["fusion"]; their curves into `main_curves`.
    Returns the histograms drawn (of the match-count rows)."""
    figures = []
    for scoring, (summary, curves) in fused["rows"].items():
        report["main"].append({"descriptor": fused["descriptor"], "scoring": scoring, "distractors": 0,
                               "summary": summary, "curves": {k: curves[k] for k in ("os_pr", "us_pr", "roc")}})
        for kind in main_curves:
            main_curves[kind][curve_label(fused["descriptor"], scoring)] = curves[kind]
        if scoring != "calibrated_gv":
            figures.append(plot_histogram_figure(curves, figures_dir, fused["descriptor"], scoring))
    report["fusion"] = {k: fused[k] for k in ("descriptor", "calibration", "combinations", "kept", "score_gaps")}
    return figures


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
        report["descriptors"].append(_descriptor_entry(setup_descriptor(name, conf, phi, sigma, source)))
    for source_family in families:
        if name not in LEARNED_DESCRIPTORS:
            family_setup = setup_descriptor(name, conf, phi, sigma, source)
        else:
            folder = (conf.family_weights or {}).get(source_family)
            if folder is None:
                report["dataset"]["notes"].append(
                    f"generalisation {source_family}→…: skipped for {name}, no model trained on "
                    f"{source_family} alone (--family-weights {source_family}=DIR)")
                continue
            family_setup = setup_descriptor(name, conf, phi, sigma, source, weights_dir=folder)
            if conf.generalisation_only:
                report["descriptors"].append(_descriptor_entry(family_setup, family=source_family))
        source_surfaces = [s for s in dataset.by_family[source_family] if s in train_split]
        vocabulary_items = dataset.photos_of(source_surfaces or dataset.by_family[source_family])
        for target_family in families:
            if source_family == target_family:
                continue
            direction = f"{source_family}→{target_family}"
            limit = conf.generalisation_max_surfaces or conf.max_surfaces
            targets = limit_surfaces(dataset, dataset.by_family[target_family], limit, conf.seed)
            gen = run_retrieval(runner, family_setup, targets, vocabulary_items, [0], direction)
            for scoring, (summary, curves) in gen["levels"][0].items():
                report["generalisation"].append({"descriptor": name, "direction": direction, "scoring": scoring,
                                                 "model_id": family_setup.backend.model_id,
                                                 "query_surfaces": len(targets), "summary": summary})
                for kind in gen_curves:
                    gen_curves[kind][curve_label(name, scoring, f" ({direction})")] = curves[kind]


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
    test_surfaces = limit_surfaces(dataset, dataset.split(conf.split), conf.max_surfaces, conf.seed)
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
    figures: list[Path] = []
    fused = None
    if conf.fusion is not None:  # first: its one pass also fills both descriptors' GV caches
        fused = run_fusion(runner, tuple(setup_descriptor(name, conf) for name in conf.fusion), test_surfaces)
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
            setup = setup_descriptor(name, conf, phi, sigma, source)
            figures += _main_experiment(runner, report, setup, test_surfaces, train_items, main_curves, figures_dir)
        if conf.generalisation:
            _generalisation(runner, report, name, gen_curves, phi, sigma, source)

    if fused is not None:
        figures += _fused_rows(report, fused, main_curves, figures_dir)
    figures += plot_curve_figures(main_curves, figures_dir, "", lambda curve: f"{curve}, {conf.split} split")
    figures += plot_curve_figures(gen_curves, figures_dir, "generalisation_",
                                  lambda curve: f"{curve}, across families")
    report["figures"] = [str(path.relative_to(out)) for path in figures]
    report["timing"] = {**runner.timing, "pairs": runner.pairs,
                        "ms_per_pair": 1000.0 * runner.pair_seconds / max(runner.pairs, 1),
                        "total_s": round(time.perf_counter() - started, 2)}
    path = write_json(report, out / "report.json")
    write_markdown(report, out / "report.md")
    return path


def cli(argv: list[str]) -> int:
    """`barkid eval`: exit status 0, 2 for bad arguments or data, 3 when a descriptor's model is missing."""
    args = build_parser(__doc__.split("\n\n")[0]).parse_args(argv)
    try:
        conf = conf_from_args(args)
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


