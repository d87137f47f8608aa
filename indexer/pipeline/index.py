"""`barkid index ...`: build a vocabulary, enroll photos, re-index after a model change.

    barkid index vocab TRAIN_PATH [--k 1000]    train, store and activate a BoW vocabulary from
                                                the photos under TRAIN_PATH (any layout below)
    barkid index enroll PATH [--hold-out N]     enroll photos; PATH is
                                                - a synth dataset (manifest.json + frame photos):
                                                  photos are cropped to the bark window with the
                                                  manifest's homographies first;
                                                - an aligned dataset (PATH/CropDataset/...);
                                                - a Bark-Id layout tree PATH/<surface_id>/*.jpg
                                                  (tree from the surface id prefix: EL-tree-5);
                                                - a folder of photos of one surface (named after
                                                  the folder, or --surface / --tree).
    barkid index reindex                        recompute every signature for the current model
                                                and vocabulary (BoW only when the model is the same)
    barkid index reindex --background --to D --positives DIR --negatives DIR
                                                upgrade the served model to D with no downtime
                                                (`upgrade`): D's signatures beside the served ones,
                                                D calibrated, then the switch; without --to, the
                                                recorded upgrade is resumed
    barkid index rollback                       serve again the model served before the switch
    barkid index status                         counts, index, threshold
    barkid index demo [--trees 4]               enroll the synthetic demo forest (`demo`)

Common flags (`cli_common`): --database-url, --data-dir (or BARKID_DATABASE_URL / BARKID_DATA_DIR),
--descriptor auto|sift|rootsift|sift-chroma|deepbark|squeezebark|sift+deepbark, --precision int8|fp32, --weights-dir,
--gv-alpha, --gv-rho.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from indexer.core.signatures import BackendUnavailable, preset
from indexer.pipeline.calibrate import DEFAULT_TARGET_FAR
from indexer.pipeline.cli_common import DESCRIPTOR_CHOICES, add_common_arguments, open_store
from indexer.pipeline.demo import enroll_demo_forest
from indexer.pipeline.enroll import enroll_path, train_vocabulary_from
from indexer.pipeline.photos import discover_photos
from indexer.pipeline.upgrade import run_upgrade, start_upgrade
from indexer.serving.backends import resolve_backend
from indexer.serving.companion import CompanionPlan, CompanionSettings, companion_plan_of
from indexer.serving.errors import NotReady
from indexer.serving.identifier import Identifier, open_identifier
from indexer.serving.leases import holder_gone_here, process_name
from indexer.serving.model_switch import (
    SWITCHED,
    model_spec,
    rollback,
    scoring_model_of,
    served_model,
    spec_descriptors,
    upgrade_summary,
)
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.database import Store, model_index_path
from models.held_out import refuse_held_out


def main(conf: dict[str, Any], inputs: dict[str, Path], out: Path) -> Path:
    """Step form of `barkid index enroll`: conf {database_url, data_dir, descriptor, precision,
    weights_dir, hold_out}, inputs {"photos": path}; writes out/enroll_report.json."""
    store = open_store(conf.get("database_url"), conf.get("data_dir"))
    try:
        identifier = open_identifier(store, conf.get("descriptor", "auto"), conf.get("precision", "int8"),
                                     conf.get("weights_dir"))
        report = enroll_path(identifier, Path(inputs["photos"]), progress=conf.get("progress", True),
                             hold_out_per_surface=int(conf.get("hold_out", 0)))
    finally:
        store.dispose()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    target = out / "enroll_report.json"
    target.write_text(json.dumps({"enrolled": report.enrolled, "duplicates": report.duplicates,
                                  "failed": report.failed, "held_out": [str(p) for p in report.held_out],
                                  "trees": report.trees, "surfaces": report.surfaces}, indent=2))
    return target


def _upgrade(args: argparse.Namespace, store: Store, progress: bool, companion_plan: CompanionPlan) -> int:
    """`reindex --background`: record the upgrade to --to (or resume the recorded one) and run it here."""
    served_spec = served_model(store) or model_spec(args.descriptor, args.precision, args.weights_dir)
    owner = process_name()
    if args.to is not None:
        start_upgrade(store, model_spec(args.to, args.to_precision, args.to_weights_dir), served_spec,
                      positives=args.positives, negatives=args.negatives, target_far=args.target_far, owner=owner)
    scoring = scoring_model_of(spec_descriptors(served_spec))

    def open_target(spec: dict[str, Any]) -> Identifier:
        backends = spec_descriptors(spec)
        return Identifier.open(store, backend=backends.backend, companion=backends.companion,
                               index_path=model_index_path(store.index_path, scoring_model_of(backends)),
                               gv_alpha=args.gv_alpha,
                               gv_rho=args.gv_rho, query_max_side=args.query_max_side,
                               similarity_tolerance=args.similarity_tolerance, prefilter=args.prefilter,
                               companion_plan=companion_plan)

    record, _ = run_upgrade(store, open_target, owner=owner, holder_gone=holder_gone_here,
                            served_scoring_model=scoring, progress=progress)
    print(json.dumps(upgrade_summary(record), indent=2))
    return 0 if record["status"] == SWITCHED else 1


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    add_common_arguments(common)
    parser = argparse.ArgumentParser(prog="barkid index", description="Build a vocabulary, enroll photos, re-index.")
    commands = parser.add_subparsers(dest="command", required=True)
    vocab = commands.add_parser("vocab", parents=[common], help="train and activate a BoW vocabulary")
    vocab.add_argument("train_path", type=Path, help="photos to train on (any enroll layout)")
    vocab.add_argument("--k", type=int, default=1000, help="number of visual words (default 1000)")
    vocab.add_argument("--seed", type=int, default=0)
    vocab.add_argument("--allow-held-out", action="store_true",
                       help="train on photos of a held-out generator's forest (refused otherwise)")
    vocab.add_argument("--phi", type=float, help="downsize factor φ (default: the descriptor's preset)")
    vocab.add_argument("--sigma", type=float, help="blur σ before detection (default: preset)")
    vocab.add_argument("--max-keypoints", type=int, help="γ, keypoints per photo (default: preset, 500)")
    vocab.add_argument("--normalise", help="illumination normalisation before detection, e.g. clahe:2:8 "
                                           "(default: the preset's, clahe:2:8; none turns it off: "
                                           "docs/decisions/illumination-normalisation.md)")
    enroll = commands.add_parser("enroll", parents=[common], help="enroll photos")
    enroll.add_argument("path", type=Path, help="synth dataset, aligned dataset, Bark-Id tree, folder or photo")
    enroll.add_argument("--hold-out", type=int, default=0, metavar="N",
                        help="leave the last N photos of each surface out (listed, for calibration)")
    enroll.add_argument("--surface", help="surface label for a folder / photo of one surface")
    enroll.add_argument("--tree", help="tree reference for all photos (default: from the surface id)")
    reindex = commands.add_parser("reindex", parents=[common], help="recompute signatures for the current model")
    reindex.add_argument("--background", action="store_true",
                         help="a model upgrade: --to's signatures beside the served model's (--descriptor), "
                              "calibrated, then switched to, while the service serves")
    reindex.add_argument("--to", choices=DESCRIPTOR_CHOICES, help="the new model (with --background)")
    reindex.add_argument("--to-precision", default="int8", choices=("int8", "fp32"))
    reindex.add_argument("--to-weights-dir", type=Path, help="folder of the new model's ONNX weights")
    reindex.add_argument("--positives", nargs="+", type=Path, default=[],
                         help="held-out photos of enrolled surfaces, to calibrate the new model")
    reindex.add_argument("--negatives", nargs="+", type=Path, default=[],
                         help="photos of surfaces never enrolled, to calibrate the new model")
    reindex.add_argument("--target-far", type=float, default=DEFAULT_TARGET_FAR)
    commands.add_parser("rollback", parents=[common], help="serve the model served before the last switch")
    commands.add_parser("status", parents=[common], help="print counts, index and threshold")
    demo = commands.add_parser("demo", parents=[common], help="enroll the synthetic demo forest")
    demo.add_argument("--trees", type=int, default=4)
    return parser


def cli(argv: list[str], settings: CompanionSettings | None = None) -> int:
    """`barkid index`; `settings`: the service's settings object (its companion plan is scored)."""
    parser = _parser()
    args = parser.parse_args(argv)
    progress = not args.no_progress
    if args.command == "vocab" and args.k < 2:
        parser.error(f"--k must be at least 2, got {args.k}")
    if args.command == "enroll" and args.hold_out < 0:
        parser.error(f"--hold-out must be >= 0, got {args.hold_out}")
    path = getattr(args, "train_path", None) or getattr(args, "path", None)
    if path is not None and not Path(path).exists():
        parser.error(f"{path}: no such file or folder")
    if args.command == "vocab":
        try:
            refuse_held_out([args.train_path], "vocabulary", args.allow_held_out)
        except ValueError as error:
            parser.error(str(error))
    store = open_store(args.database_url, args.data_dir)
    try:
        if args.command == "vocab":
            backend = resolve_backend(args.descriptor, args.precision, args.weights_dir)
            try:
                conf = preset(backend.name, phi=args.phi, sigma=args.sigma, max_keypoints=args.max_keypoints,
                              normalise=args.normalise)
            except ValueError as error:
                parser.error(str(error))
            items = discover_photos(args.train_path, data_dir=store.data_dir, progress=progress)
            vocabulary = train_vocabulary_from(items, backend, conf, k=args.k, seed=args.seed, progress=progress)
            file = store.data_dir / "vocabularies" / f"{vocabulary.version}.npz"
            vocabulary.save(file)
            save_vocabulary(store, vocabulary, path=file, signature_conf=conf)
            print(f"vocabulary {vocabulary.version}: k={vocabulary.k} for {backend.model_id}, from "
                  f"{len(items)} photos; active. Run `barkid index reindex` if photos are already enrolled.")
            return 0
        if args.command == "demo":
            demo = enroll_demo_forest(store, descriptor=args.descriptor, precision=args.precision,
                                      weights_dir=args.weights_dir, trees=args.trees, gv_alpha=args.gv_alpha,
                                      gv_rho=args.gv_rho, query_max_side=args.query_max_side,
                                      similarity_tolerance=args.similarity_tolerance, progress=progress)
            print(json.dumps(demo.to_json(), indent=2))
            return 0
        if args.command == "rollback":
            record = rollback(store)
            print(f"rollback: serving {(served_model(store) or {}).get('descriptor', args.descriptor)} again "
                  f"(the upgrade is {record['status']})")
            return 0
        if args.command == "reindex" and args.background:
            return _upgrade(args, store, progress, companion_plan_of(settings))
        identifier = open_identifier(store, args.descriptor, args.precision, args.weights_dir,
                                     gv_alpha=args.gv_alpha, gv_rho=args.gv_rho, query_max_side=args.query_max_side,
                                     similarity_tolerance=args.similarity_tolerance, prefilter=args.prefilter,
                                     companion_plan=companion_plan_of(settings))
        if args.command == "enroll":
            report = enroll_path(identifier, args.path, progress=progress, hold_out_per_surface=args.hold_out,
                                 surface=args.surface, tree=args.tree)
            print(report.summary())
            for file, reason in report.failed:
                print(f"  failed: {file}: {reason}", file=sys.stderr)
            if report.held_out:
                print("held out:\n" + "\n".join(f"  {p}" for p in report.held_out))
            return 0 if not report.failed else 1
        if args.command == "reindex":
            counts = identifier.reindex(progress=progress)
            print("reindex: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
            return 0
        print(json.dumps(identifier.status(), indent=2))
        return 0
    except (NotReady, BackendUnavailable, ValueError) as error:  # UpgradeConflict is a ValueError
        print(f"barkid index {args.command}: {error}", file=sys.stderr)
        return 1
    finally:
        store.dispose()


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
