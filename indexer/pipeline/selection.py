"""`barkid select`: the selection record `auto` reads — which descriptor leads SIFT where.

    barkid select --standard REPORT --harsh REPORT --held-out-family REPORT --family NAME
                  [--held-out-generator REPORT --generator NAME] [--min-share CONDITION=SHARE ...]
                  [--registry RESULT.json ...] [--fusion-cost RESULT.json] [--time-budget-ms 500]
                  [--budget-ratio 1.15] [--out models/weights/selection.json]
    barkid select [--registry RESULT.json ...] [--fusion-cost RESULT.json] --update models/weights/selection.json

Each REPORT is the report.json of one `barkid eval DATA --descriptor sift,deepbark,...
--scoring gv --gv-alpha 10 --gv-rho 0.2 [--fusion sift+deepbark]` run (the service's GV; a
fusion enters as a candidate by its sum-of-GV row, the score the service serves) on held-out test surfaces of
one condition: standard light, harsh light, and a bark family the learned models never saw
(`--family` names it), and optionally bark of a generator that no training, vocabulary or choice
saw (`--held-out-generator`, `--generator` names it). The record keeps, per candidate descriptor
and condition, its GV mAP, SIFT's from the same run and the share of SIFT's remaining error it
closes, (candidate − SIFT) / (1 − SIFT), with the run's command, data and counts, the least share
a condition asks (`--min-share`, 0 by default: any lead), and the choice that
`indexer.serving.backends.auto_choice` makes from it (docs/decisions/auto-selection.md). Every
path it holds is relative to the repository or written `$BARKID_DATA_ROOT/...`, never one
machine's absolute path.

`--registry` adds what a registry needs (`benchmarks/registry.py` results: look-alike bark,
another light, the served pre-filter): per descriptor its right-tree rate and p50 at the
largest gallery measured for SIFT and every candidate, and the time budget; `auto` then also
rules out a candidate that finds the right tree less often than SIFT there, or is over the budget
while SIFT is not (`backends.registry_verdict`). `--fusion-cost` adds the fusion's cost
(`benchmarks/fusion_cost.py --out` result: its identify time as a ratio to SIFT's in one run,
against the `--budget-ratio`, and both p50s), which the choice states (`backends.cost_verdict`).
`--update` adds them to an existing record.
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from indexer.serving.backends import (
    BASELINE_DESCRIPTOR,
    DEFAULT_BUDGET_RATIO,
    DEFAULT_TIME_BUDGET_MS,
    FUSIONS,
    OPTIONAL_CONDITIONS,
    SELECTION_CONDITIONS,
    SHIPPED_WEIGHTS_DIR,
    auto_choice,
    share_of_error,
    split_descriptor,
)
from indexer.serving.defaults import GV_ALPHA, GV_RHO, GV_SIMILARITY_TOLERANCE
from models.files import write_durable
from models.paths import REPO_ROOT, recorded_path, recorded_text

SELECTION_FORMAT = "barkid-selection/1"
CONDITIONS = SELECTION_CONDITIONS + OPTIONAL_CONDITIONS  # what `barkid select` takes a report of
NAMED = {"held_out_family": "family", "held_out_generator": "generator"}  # the condition's row names its bark
DEFAULT_OUT = SHIPPED_WEIGHTS_DIR / "selection.json"
# The fused row of `barkid eval --fusion` that is what the service serves for a fusion: with the
# similarity check (`--similarity-tolerance`), the check on both descriptors' matches together
# ("union_gv", as indexer.serving.identifier scores); in a report made without it, the sum of
# both descriptors' GV counts, what the service scored before the check (docs/decisions/served-fusion.md).
SERVED_FUSION_SCORING = "union_gv"
SERVED_FUSION_SCORING_WITHOUT_CHECK = "sum_gv"


class SelectionError(ValueError):
    """A report that cannot enter the record (unreadable, wrong GV, no SIFT run, no GV scoring)."""


def portable_path(path: str | Path) -> str:
    """`path` as the record writes it: `$BARKID_DATA_ROOT/...` or repository-relative
    (`models.paths.recorded_path`); a path outside both by the longest tail of it that names a
    file of the repository (another checkout's script), else its name after ".../"."""
    recorded = recorded_path(path)
    if not Path(recorded).is_absolute():
        return recorded
    parts = Path(recorded).parts[1:]
    for start in range(len(parts)):
        tail = Path(*parts[start:])
        if (REPO_ROOT / tail).exists():
            return tail.as_posix()
    return f".../{Path(recorded).name}"


def portable_text(text: str) -> str:
    """A recorded command line with every absolute path in it written as `portable_path` does."""
    return " ".join(portable_path(word) if word.startswith("/") else word for word in recorded_text(text).split(" "))


def _gv_maps(report: dict[str, Any], path: Path) -> dict[str, float]:
    """{descriptor: GV mAP} of a report's main experiment without distractors; a servable fusion
    (`FUSIONS`, measured by `barkid eval --fusion`) by its `SERVED_FUSION_SCORING` row, the score
    the service computes for it."""
    fused = (SERVED_FUSION_SCORING if report.get("conf", {}).get("similarity_tolerance") is not None
             else SERVED_FUSION_SCORING_WITHOUT_CHECK)
    maps = {row["descriptor"]: float(row["summary"]["map"]) for row in report.get("main", [])
            if int(row.get("distractors", 0)) == 0 and (
                row.get("scoring") == "gv"
                or (row.get("descriptor") in FUSIONS and row.get("scoring") == fused))}
    if BASELINE_DESCRIPTOR not in maps:
        raise SelectionError(f"{path}: no {BASELINE_DESCRIPTOR} GV result; run barkid eval with "
                             f"--descriptor {BASELINE_DESCRIPTOR},... --scoring gv")
    return maps


def _model_ids(report: dict[str, Any]) -> dict[str, str | None]:
    """{descriptor: model id} of a report; a fusion's is its learned companion's (what the
    service checks the weights it loads against)."""
    ids = {d["descriptor"]: d.get("model_id") for d in report.get("descriptors", [])}
    for name in FUSIONS:
        companion = split_descriptor(name)[1]
        if companion in ids:
            ids[name] = ids[companion]
    return ids


def _synth_source(dataset_root: str) -> dict[str, Any] | None:
    """What rendered the data (seed, light, families) when it is a `barkid align` output of a
    `barkid synth` folder; None otherwise."""
    try:
        alignment = json.loads((Path(dataset_root) / "alignment.json").read_text())
        source = Path(alignment.get("input") or alignment.get("source") or "")
        manifest = json.loads((source / "manifest.json").read_text())
    except (OSError, ValueError, TypeError, AttributeError):
        return None
    families = sorted({s.get("family") for s in manifest.get("surfaces", []) if s.get("family")})
    return {"path": portable_path(source), "seed": manifest.get("seed"), "light": manifest.get("light"),
            "families": families}


def read_condition(path: Path) -> dict[str, Any]:
    """One condition's run: its GV mAPs, model ids, command, data and counts (raises
    SelectionError when it is not a service-GV `barkid eval` report)."""
    try:
        report = json.loads(Path(path).read_text())
    except (OSError, ValueError) as error:
        raise SelectionError(f"{path}: not a readable report.json ({error})") from error
    if not isinstance(report, dict) or not str(report.get("format", "")).startswith("barkid-eval/"):
        raise SelectionError(f"{path}: not a barkid eval report")
    conf = report.get("conf", {})
    alpha, rho = conf.get("gv_alpha"), conf.get("gv_rho")
    if alpha != GV_ALPHA or rho is None or abs(float(rho) - GV_RHO) > 1e-9:
        raise SelectionError(f"{path}: measured with GV α={alpha}, ρ={rho}; the service scores with "
                             f"α={GV_ALPHA}, ρ={GV_RHO} (--gv-alpha {GV_ALPHA} --gv-rho {GV_RHO})")
    tolerance = conf.get("similarity_tolerance")
    if tolerance is not None and abs(float(tolerance) - GV_SIMILARITY_TOLERANCE) > 1e-9:
        raise SelectionError(f"{path}: measured with --similarity-tolerance {tolerance}; the service checks at "
                             f"{GV_SIMILARITY_TOLERANCE:g}")
    dataset = report.get("dataset", {})
    command, root = report.get("command"), dataset.get("root")
    run = {"report": portable_path(path), "command": portable_text(command) if command else command,
           "data": portable_path(root) if root else root, "test_surfaces": dataset.get("test_surfaces"),
           "precision": conf.get("precision"), "gv_alpha": alpha, "gv_rho": rho,
           "similarity_tolerance": tolerance,
           "maps": _gv_maps(report, Path(path)),
           "model_ids": _model_ids(report)}
    synth = _synth_source(str(dataset.get("root", "")))
    if synth is not None:
        run["rendered"] = synth
    return run


def _one_tolerance(runs: dict[str, dict[str, Any]]) -> float | None:
    """The similarity tolerance every run was measured with (SelectionError when they differ:
    one record compares one scoring)."""
    tolerances = {run.get("similarity_tolerance") for run in runs.values()}
    if len(tolerances) > 1:
        raise SelectionError(f"the reports were measured with different --similarity-tolerance: {sorted(map(str, tolerances))}")
    return tolerances.pop() if tolerances else None


def rule_text(registry: bool, cost: bool = False) -> str:
    """The rule `auto_choice` applies, in words (with the registry's and the cost's parts when the
    record holds them)."""
    sift = BASELINE_DESCRIPTOR
    text = (f"auto serves a learned descriptor (or a fusion) only when it closes more than min_share_of_error "
            f"of {sift}'s remaining error, (GV mAP - {sift}'s) / (1 - {sift}'s) from the same run, under every "
            f"condition of {list(SELECTION_CONDITIONS)} and of {list(OPTIONAL_CONDITIONS)} where measured; of "
            f"several, the largest smallest share; otherwise {sift}")
    if registry:
        text += (f"; at registry size it must also find the right tree at least as often as {sift} and answer "
                 f"within the time budget whenever {sift} does")
    if cost:
        text += (f"; a fusion's p50 must be within the time budget whenever {sift}'s is, and its cost as a ratio "
                 f"to {sift}'s identify time is stated against the budget ratio")
    return text


def _rechosen(record: dict[str, Any]) -> dict[str, Any]:
    """The record with its rule text and choice brought up to this rule."""
    record.setdefault("min_share_of_error", {c: 0.0 for c in CONDITIONS})
    record["rule"] = rule_text(isinstance(record.get("registry"), dict), isinstance(record.get("cost"), dict))
    choice = auto_choice(record)
    record["chosen"] = {"descriptor": choice.descriptor, "reason": choice.reason}
    return record


def build_record(runs: dict[str, dict[str, Any]], family: str | None, command: str,
                 generator: str | None = None, min_share: dict[str, float] | None = None) -> dict[str, Any]:
    """The record from the runs of each condition ({condition: `read_condition`}); `min_share`:
    {condition: the least share of SIFT's error a candidate must close there} (absent: 0)."""
    named = {"held_out_family": family, "held_out_generator": generator}
    names = sorted({d for run in runs.values() for d in run["maps"]} - {BASELINE_DESCRIPTOR})
    candidates: dict[str, Any] = {}
    for name in names:
        model_ids = {run["model_ids"].get(name) for run in runs.values() if name in run["maps"]}
        conditions = {}
        for condition, run in runs.items():
            if name not in run["maps"]:
                continue
            ours, sift = run["maps"][name], run["maps"][BASELINE_DESCRIPTOR]
            conditions[condition] = {"map": round(ours, 4), "sift_map": round(sift, 4),
                                     "share_of_error": round(share_of_error(ours, sift), 4),
                                     "test_surfaces": run["test_surfaces"]}
            if named.get(condition):
                conditions[condition][NAMED[condition]] = named[condition]
        candidates[name] = {"model_id": model_ids.pop() if len(model_ids) == 1 else None,
                            "conditions": conditions}
    record: dict[str, Any] = {
        "format": SELECTION_FORMAT,
        "rule": rule_text(False),
        "min_share_of_error": {c: float((min_share or {}).get(c, 0.0)) for c in CONDITIONS},
        "scoring": {"kind": "gv", "gv_alpha": GV_ALPHA, "gv_rho": GV_RHO,
                    "similarity_tolerance": _one_tolerance(runs)},
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": command,
        "runs": {c: {k: v for k, v in run.items() if k not in ("maps", "model_ids")} for c, run in runs.items()},
        "candidates": candidates,
    }
    choice = auto_choice(record)
    record["chosen"] = {"descriptor": choice.descriptor, "reason": choice.reason}
    return record


def read_registry(paths: list[Path], time_budget_ms: float = DEFAULT_TIME_BUDGET_MS) -> dict[str, Any]:
    """The registry section from `benchmarks/registry.py` results: the largest gallery where SIFT
    and at least one other descriptor were measured under the served pre-filter."""
    from indexer.serving.defaults import PREFILTER

    rows: dict[int, dict[str, dict[str, Any]]] = {}
    for path in paths:
        try:
            result = json.loads(Path(path).read_text())
            name = str(result.get("served_descriptor") or result["descriptor"])
            if result["prefilter"] != PREFILTER:
                continue
            row = {"right": float(result["right"]), "novel": float(result["novel"]),
                   "recall200": float(result["recall200"]), "p50_ms": float(result["p50_ms"]),
                   "p95_ms": float(result["p95_ms"]), "prefilter": result["prefilter"],
                   "test_queries": int(result["test_queries"]), "novel_queries": int(result["novel_queries"]),
                   "cpu": (result.get("machine") or {}).get("cpu"), "result": portable_path(path)}
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise SelectionError(f"{path}: not a registry result ({error})") from error
        if name == "auto":
            raise SelectionError(f"{path}: measured `auto` without naming what it served (served_descriptor)")
        rows.setdefault(int(result["photos"]), {})[name] = row
    sizes = [n for n, by_name in rows.items() if BASELINE_DESCRIPTOR in by_name and len(by_name) > 1]
    if not sizes:
        raise SelectionError(f"no gallery size with {BASELINE_DESCRIPTOR} and another descriptor under {PREFILTER}")
    photos = max(sizes)
    return {"photos": photos, "time_budget_ms": float(time_budget_ms), "prefilter": PREFILTER,
            "descriptors": rows[photos]}


def with_registry(record: dict[str, Any], registry: dict[str, Any]) -> dict[str, Any]:
    """The record with its registry section replaced and its choice made again."""
    return _rechosen(dict(record, registry=registry))


def read_cost(path: Path, budget_ratio: float = DEFAULT_BUDGET_RATIO,
              time_budget_ms: float = DEFAULT_TIME_BUDGET_MS) -> dict[str, Any]:
    """The cost section from a `benchmarks/fusion_cost.py --out` result: the served plan's identify
    time as a ratio to SIFT's in that run, the budget, both p50s, the plan, the CPU."""
    try:
        result = json.loads(Path(path).read_text())
        summary = result["summary"]
        cost = {"descriptor": str(summary["descriptor"]), "ratio": round(float(summary["ratio"]), 3),
                "budget_ratio": float(budget_ratio), "sift_p50_ms": round(float(summary["sift_p50_ms"]), 1),
                "served_p50_ms": round(float(summary["served_p50_ms"]), 1), "time_budget_ms": float(time_budget_ms),
                "plan": summary.get("served_plan"), "companion_plan": summary.get("companion_plan"),
                "candidates": result.get("candidates_searched"),
                "prefilter": result.get("prefilter"), "cpu": (result.get("cpu") or {}).get("model"),
                "isa": (result.get("cpu") or {}).get("isa"), "result": portable_path(path),
                "command": portable_text(str(result.get("command") or ""))}
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise SelectionError(f"{path}: not a fusion_cost result ({error})") from error
    if cost["descriptor"] not in FUSIONS:
        raise SelectionError(f"{path}: measured {cost['descriptor']!r}, not a fusion of {list(FUSIONS)}")
    cost["within_budget"] = cost["ratio"] <= cost["budget_ratio"]
    return cost


def with_cost(record: dict[str, Any], cost: dict[str, Any]) -> dict[str, Any]:
    """The record with its cost section replaced and its choice made again."""
    return _rechosen(dict(record, cost=cost))


def main(conf: dict[str, Any], inputs: dict[str, Path], out: Path) -> Path:
    """Step form: conf {family, generator, min_share, command, registry, fusion_cost, time_budget_ms,
    budget_ratio}, inputs {condition: report.json} for every condition of `CONDITIONS` present;
    writes the record to `out` (a .json path, or a folder to hold selection.json) and returns its path."""
    unknown = set(inputs) - set(CONDITIONS)
    if unknown:
        raise SelectionError(f"unknown conditions {sorted(unknown)}; expected {list(CONDITIONS)}")
    runs = {c: read_condition(Path(inputs[c])) for c in CONDITIONS if c in inputs}
    record = build_record(runs, conf.get("family"), conf.get("command", "barkid select (API)"),
                          conf.get("generator"), conf.get("min_share"))
    record = _with_measurements(record, conf)
    out = Path(out)
    target = out if out.suffix == ".json" else out / "selection.json"
    target.parent.mkdir(parents=True, exist_ok=True)
    write_durable(target, (json.dumps(record, indent=1) + "\n").encode())
    return target


def _with_measurements(record: dict[str, Any], conf: dict[str, Any]) -> dict[str, Any]:
    """The record with conf's registry results and fusion cost, where given."""
    budget_ms = conf.get("time_budget_ms") or DEFAULT_TIME_BUDGET_MS
    if conf.get("registry"):
        record = with_registry(record, read_registry(conf["registry"], budget_ms))
    if conf.get("fusion_cost"):
        record = with_cost(record, read_cost(conf["fusion_cost"], conf.get("budget_ratio") or DEFAULT_BUDGET_RATIO,
                                             budget_ms))
    return record


def _min_shares(values: list[str] | None) -> dict[str, float]:
    """--min-share CONDITION=SHARE ... -> {condition: share}."""
    out = {}
    for value in values or []:
        condition, _, share = value.partition("=")
        if condition not in CONDITIONS:
            raise SelectionError(f"--min-share {value}: unknown condition; expected one of {list(CONDITIONS)}")
        try:
            out[condition] = float(share)
        except ValueError as error:
            raise SelectionError(f"--min-share {value}: {share!r} is not a number") from error
        if not 0.0 <= out[condition] < 1.0:
            raise SelectionError(f"--min-share {value}: a share of the error is in [0, 1)")
    return out


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="barkid select", description=__doc__.split("\n\n")[0])
    parser.add_argument("--standard", type=Path, help="report.json of held-out surfaces under standard light")
    parser.add_argument("--harsh", type=Path, help="report.json of held-out surfaces under harsh light")
    parser.add_argument("--held-out-family", type=Path,
                        help="report.json of a bark family the learned models were not trained on")
    parser.add_argument("--family", help="the held-out family's name (e.g. lenticel)")
    parser.add_argument("--held-out-generator", type=Path,
                        help="report.json of bark from a generator no training, vocabulary or choice saw (optional)")
    parser.add_argument("--generator", help="the held-out generator's name")
    parser.add_argument("--min-share", action="append", metavar="CONDITION=SHARE",
                        help="the least share of SIFT's remaining error a candidate must close under a condition "
                             "(default 0: any lead); repeat per condition")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"record path (default {DEFAULT_OUT})")
    parser.add_argument("--registry", type=Path, nargs="+", help="benchmarks/registry.py results (JSON)")
    parser.add_argument("--fusion-cost", type=Path, help="benchmarks/fusion_cost.py --out result (JSON)")
    parser.add_argument("--time-budget-ms", type=float, default=DEFAULT_TIME_BUDGET_MS,
                        help=f"p50 a 12 MP identification may take (default {DEFAULT_TIME_BUDGET_MS:.0f})")
    parser.add_argument("--budget-ratio", type=float, default=DEFAULT_BUDGET_RATIO,
                        help=f"the most a fusion's identify time may be of SIFT's (default {DEFAULT_BUDGET_RATIO})")
    parser.add_argument("--update", type=Path, metavar="RECORD",
                        help="add --registry / --fusion-cost to this existing record (written back in place)")
    return parser


def cli(argv: list[str]) -> int:
    """`barkid select`: exit status 0, 2 for a report that cannot enter the record."""
    parser = _parser()
    args = parser.parse_args(argv)
    inputs = {c: getattr(args, c) for c in CONDITIONS if getattr(args, c) is not None}
    if args.update is not None and (inputs or not (args.registry or args.fusion_cost)):
        parser.error("--update takes --registry or --fusion-cost and no condition report")
    if not inputs and args.update is None:
        parser.error("name at least one report: --standard, --harsh, --held-out-family, --held-out-generator")
    conf = {"family": args.family, "generator": args.generator, "registry": args.registry,
            "fusion_cost": args.fusion_cost, "time_budget_ms": args.time_budget_ms, "budget_ratio": args.budget_ratio,
            "command": portable_text("barkid select " + " ".join(argv))}
    try:
        conf["min_share"] = _min_shares(args.min_share)
        if args.update is not None:
            record = _with_measurements(json.loads(args.update.read_text()), conf)
            write_durable(args.update, (json.dumps(record, indent=1) + "\n").encode())
            path = args.update
        else:
            path = main(conf, inputs, args.out)
    except (SelectionError, OSError, ValueError) as error:
        print(f"barkid select: {error}", file=sys.stderr)
        return 2
    _print_record(json.loads(path.read_text()))
    print(f"record: {path}")
    return 0


def _print_record(record: dict[str, Any]) -> None:
    for name, entry in record["candidates"].items():
        for condition, row in entry["conditions"].items():
            share = row.get("share_of_error", share_of_error(row["map"], row["sift_map"]))
            print(f"{name:<16} {condition:<18} GV mAP {row['map']:.3f}  sift {row['sift_map']:.3f}  "
                  f"closes {share:.0%} of sift's error")
    registry = record.get("registry")
    if registry:
        for name, row in registry["descriptors"].items():
            print(f"{name:<16} registry {registry['photos']:>7} photos  right {row['right']:.3f}  p50 {row['p50_ms']:.0f} ms")
    cost = record.get("cost")
    if cost:
        print(f"{cost['descriptor']:<16} cost {cost['ratio']:.2f}× sift (budget {cost['budget_ratio']:.2f}×), "
              f"p50 {cost['served_p50_ms']:.0f} ms vs {cost['sift_p50_ms']:.0f} ms on {cost['cpu']}")
    print(f"auto serves {record['chosen']['descriptor']}: {record['chosen']['reason']}")


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
