"""`barkid select`: the selection record `auto` reads — which descriptor leads SIFT where.

    barkid select --standard REPORT --harsh REPORT --held-out-family REPORT --family NAME
                  [--held-out-generator REPORT --generator NAME] [--min-share CONDITION=SHARE ...]
                  [--registry RESULT.json ...] [--fusion-cost RESULT.json] [--time-budget-ms 500]
                  [--budget-ratio 1.15] [--out models/weights/selection.json]
    barkid select [--standard REPORT ...] [--registry RESULT.json ...] [--fusion-cost RESULT.json]
                  --update models/weights/selection.json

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

`--registry` adds what a registry needs (`benchmarks/registry.py` results, one per gallery size and
descriptor: look-alike bark, another light, the served pre-filter): per size and descriptor
its right-tree rate, never-enrolled novel rate, recall@200, p50 and p95; the registry targets
(`REGISTRY_TARGETS`, the p50's is the time budget) and whether each is met at the largest size
measured, which says when it is smaller than the target's. `auto` then also rules out a
candidate that finds the right tree less often than SIFT at the largest gallery measured beside
it, or is over the budget while SIFT is not, and states its p50 against the budget
(`backends.registry_verdict`). `--fusion-cost` adds the fusion's cost
(`benchmarks/fusion_cost.py --out` result: its identify time as a ratio to SIFT's in one run,
against the `--budget-ratio`, and both p50s), which the choice states (`backends.cost_verdict`).
`--update` adds them to an existing record, and measures again the conditions it is given reports
of (their runs and figures replaced, the others kept; each update listed under `updated`).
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
# What a registry needs (the registry targets: 10⁵ photos of look-alike bark, queried under another
# light than enrolled, the served descriptor, 2 cores); the p50 target is the time budget.
REGISTRY_TARGETS = {"photos": 100_000, "right": 0.95, "novel": 0.99, "recall200": 0.98, "p50_ms": DEFAULT_TIME_BUDGET_MS,
                    "p95_ms": 800.0}
_AT_MOST = ("p50_ms", "p95_ms")  # targets that are ceilings; the others are floors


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
        text += (f"; at the largest registry gallery measured beside {sift} (same gallery, served pre-filter) it must "
                 f"also find the right tree at least as often as {sift} and answer within the time budget whenever "
                 f"{sift} does, and its p50 there is stated against the time budget")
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


def with_conditions(record: dict[str, Any], runs: dict[str, dict[str, Any]], family: str | None,
                    generator: str | None = None) -> dict[str, Any]:
    """The record with the conditions of `runs` ({condition: `read_condition`}) measured again:
    their runs and every candidate's figures there replaced, the other conditions' kept as they
    were. Raises SelectionError when a run measured another learned model than the record's
    candidate still holds figures of, or another similarity tolerance than the record's."""
    fresh = build_record(runs, family, "", generator)
    tolerance = (record.get("scoring") or {}).get("similarity_tolerance")
    if fresh["scoring"]["similarity_tolerance"] != tolerance:
        raise SelectionError(f"the reports were measured with --similarity-tolerance "
                             f"{fresh['scoring']['similarity_tolerance']}, the record with {tolerance}")
    order = {c: i for i, c in enumerate(CONDITIONS)}
    candidates = {name: dict(entry, conditions={c: v for c, v in (entry.get("conditions") or {}).items() if c not in runs})
                  for name, entry in (record.get("candidates") or {}).items()}
    for name, entry in fresh["candidates"].items():
        kept = candidates.get(name, {})
        if kept.get("conditions") and kept.get("model_id") != entry["model_id"]:
            raise SelectionError(f"{name}: the record measured {kept.get('model_id')}, these reports "
                                 f"{entry['model_id']}; write a new record from every condition")
        candidates[name] = {"model_id": entry["model_id"], "conditions": {**kept.get("conditions", {}), **entry["conditions"]}}
    for entry in candidates.values():
        entry["conditions"] = dict(sorted(entry["conditions"].items(), key=lambda item: order.get(item[0], len(order))))
        for row in entry["conditions"].values():  # kept rows of a record from before shares were stated
            if "share_of_error" not in row and {"map", "sift_map"} <= set(row):
                row["share_of_error"] = round(share_of_error(row["map"], row["sift_map"]), 4)
    merged_runs = {**(record.get("runs") or {}), **fresh["runs"]}
    return _rechosen(dict(record, candidates=candidates,
                          runs=dict(sorted(merged_runs.items(), key=lambda item: order.get(item[0], len(order))))))


def _registry_row(path: Path) -> tuple[str, int, Any, dict[str, Any]]:
    """(descriptor, photos, gallery seed, row) of one `benchmarks/registry.py` result; row None for
    another pre-filter than the served one."""
    from indexer.serving.defaults import PREFILTER

    try:
        result = json.loads(Path(path).read_text())
        name = str(result.get("served_descriptor") or result["descriptor"])
        photos, seed = int(result["photos"]), result.get("gallery_seed")
        if result["prefilter"] != PREFILTER:
            return name, photos, seed, None
        row = {"right": float(result["right"]), "novel": float(result["novel"]),
               "recall200": float(result["recall200"]), "p50_ms": float(result["p50_ms"]),
               "p95_ms": float(result["p95_ms"]), "rss_mb": result.get("rss_mb"),
               "ambiguous": result.get("ambiguous"), "prefilter": result["prefilter"],
               "vote_space": result.get("vote_space") or "raw",  # a result from before vote spaces: raw
               "test_queries": int(result["test_queries"]), "novel_queries": int(result["novel_queries"]),
               "cpu": (result.get("machine") or {}).get("cpu"), "result": portable_path(path),
               "command": portable_text(str(result.get("command") or ""))}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        raise SelectionError(f"{path}: not a registry result ({error})") from error
    if name == "auto":
        raise SelectionError(f"{path}: measured `auto` without naming what it served (served_descriptor)")
    return name, photos, seed, row


def registry_targets_met(row: dict[str, Any], photos: int, targets: dict[str, Any]) -> dict[str, Any]:
    """Each registry target against `row`, measured among `photos` photos: {"photos", figure:
    {"value", "target", "met"}, "all_met", "target_size_measured", "says"}; a target is met only
    at the size measured, which says so plainly when it is smaller than the target's."""
    met: dict[str, Any] = {"photos": photos}
    for figure, target in targets.items():
        if figure == "photos":
            continue
        value = float(row[figure])
        met[figure] = {"value": value, "target": target,
                       "met": value <= target if figure in _AT_MOST else value >= target}
    met["all_met"] = all(v["met"] for v in met.values() if isinstance(v, dict))
    met["target_size_measured"] = photos >= int(targets["photos"])
    size = "" if met["target_size_measured"] else f"; {int(targets['photos'])} photos were not measured"
    met["says"] = f"at {photos} photos{size}: " + ", ".join(
        f"{figure} {v['value']:g} {'≤' if figure in _AT_MOST else '≥'} {v['target']:g} {'met' if v['met'] else 'not met'}"
        for figure, v in met.items() if isinstance(v, dict))
    return met


def read_registry(paths: list[Path], time_budget_ms: float = DEFAULT_TIME_BUDGET_MS) -> dict[str, Any]:
    """The registry section from `benchmarks/registry.py` results (one per size and descriptor):
    per gallery size and descriptor the served pre-filter's figures; the largest gallery where
    SIFT and another descriptor were measured (`photos`); the registry
    targets and, per descriptor at the largest size it was measured beside SIFT, which are met.
    Raises SelectionError for an unreadable result, two results of one descriptor and size, or
    one size measured on galleries of different seeds or with votes in different spaces (a result
    without its `vote_space` voted in the raw one; the section names the judged size's)."""
    from indexer.serving.defaults import PREFILTER

    sizes: dict[int, dict[str, dict[str, Any]]] = {}
    seeds: dict[int, set] = {}
    for path in paths:
        name, photos, seed, row = _registry_row(path)
        if row is None:
            continue
        if name in sizes.get(photos, {}):
            raise SelectionError(f"{path}: a second {PREFILTER} result of {name} at {photos} photos")
        sizes.setdefault(photos, {})[name] = row
        seeds.setdefault(photos, set()).add(seed)
    for photos, seen in seeds.items():
        if len(seen) > 1:
            raise SelectionError(f"the results at {photos} photos come from galleries of different seeds {sorted(map(str, seen))}")
        spaces = {row["vote_space"] for row in sizes[photos].values()}
        if len(spaces) > 1:  # votes in another space find other candidates: not one comparison
            raise SelectionError(f"the results at {photos} photos voted in different spaces {sorted(spaces)}")
    judged = [n for n, by_name in sizes.items() if BASELINE_DESCRIPTOR in by_name and len(by_name) > 1]
    if not judged:
        raise SelectionError(f"no gallery size with {BASELINE_DESCRIPTOR} and another descriptor under {PREFILTER}")
    targets = {**REGISTRY_TARGETS, "p50_ms": float(time_budget_ms)}
    largest = {name: max(n for n in judged if name in sizes[n]) for n in judged for name in sizes[n]}
    photos = max(judged)
    return {"photos": photos, "time_budget_ms": float(time_budget_ms), "prefilter": PREFILTER,
            "vote_space": next(iter({row["vote_space"] for row in sizes[photos].values()})),
            "gallery_seed": seeds[photos].pop(), "sizes": {str(n): sizes[n] for n in sorted(sizes)}, "targets": targets,
            "targets_met": {name: registry_targets_met(sizes[n][name], n, targets) for name, n in sorted(largest.items())}}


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
                        help="add --registry / --fusion-cost and the condition reports given to this existing "
                             "record, the other conditions kept (written back in place)")
    return parser


def cli(argv: list[str]) -> int:
    """`barkid select`: exit status 0, 2 for a report that cannot enter the record."""
    parser = _parser()
    args = parser.parse_args(argv)
    inputs = {c: getattr(args, c) for c in CONDITIONS if getattr(args, c) is not None}
    if args.update is not None and not (inputs or args.registry or args.fusion_cost):
        parser.error("--update takes condition reports, --registry or --fusion-cost")
    if not inputs and args.update is None:
        parser.error("name at least one report: --standard, --harsh, --held-out-family, --held-out-generator")
    conf = {"family": args.family, "generator": args.generator, "registry": args.registry,
            "fusion_cost": args.fusion_cost, "time_budget_ms": args.time_budget_ms, "budget_ratio": args.budget_ratio,
            "command": portable_text("barkid select " + " ".join(argv))}
    try:
        conf["min_share"] = _min_shares(args.min_share)
        if args.update is not None:
            path = _update(args.update, inputs, conf)
        else:
            path = main(conf, inputs, args.out)
    except (SelectionError, OSError, ValueError) as error:
        print(f"barkid select: {error}", file=sys.stderr)
        return 2
    _print_record(json.loads(path.read_text()))
    print(f"record: {path}")
    return 0


def _update(path: Path, inputs: dict[str, Path], conf: dict[str, Any]) -> Path:
    """`--update RECORD`: the conditions of `inputs` measured again (`with_conditions`), then
    conf's registry results and fusion cost; the record lists each update (date, command,
    conditions) under `updated` and is written back in place."""
    record = json.loads(Path(path).read_text())
    if inputs:
        runs = {c: read_condition(Path(inputs[c])) for c in CONDITIONS if c in inputs}
        family = conf.get("family") or _named(record, "held_out_family")
        record = with_conditions(record, runs, family, conf.get("generator") or _named(record, "held_out_generator"))
    record = _with_measurements(record, conf)
    record["updated"] = [*record.get("updated", []), {"date": datetime.now(UTC).isoformat(timespec="seconds"),
                                                      "command": conf["command"], "conditions": sorted(inputs)}]
    write_durable(Path(path), (json.dumps(record, indent=1) + "\n").encode())
    return Path(path)


def _named(record: dict[str, Any], condition: str) -> str | None:
    """The bark a record's condition names (its family or generator), None when none."""
    for entry in (record.get("candidates") or {}).values():
        name = ((entry.get("conditions") or {}).get(condition) or {}).get(NAMED[condition])
        if name:
            return name
    return None


def _print_record(record: dict[str, Any]) -> None:
    for name, entry in record["candidates"].items():
        for condition, row in entry["conditions"].items():
            share = row.get("share_of_error", share_of_error(row["map"], row["sift_map"]))
            print(f"{name:<16} {condition:<18} GV mAP {row['map']:.3f}  sift {row['sift_map']:.3f}  "
                  f"closes {share:.0%} of sift's error")
    registry = record.get("registry")
    if registry:
        for photos, rows in (registry.get("sizes") or {}).items():
            for name, row in rows.items():
                print(f"{name:<16} registry {photos:>7} photos  right {row['right']:.3f}  novel {row['novel']:.3f}  "
                      f"recall@200 {row['recall200']:.3f}  p50 {row['p50_ms']:.0f} ms  p95 {row['p95_ms']:.0f} ms")
        for name, met in registry.get("targets_met", {}).items():
            print(f"{name:<16} registry targets {met['says']}")
    cost = record.get("cost")
    if cost:
        print(f"{cost['descriptor']:<16} cost {cost['ratio']:.2f}× sift (budget {cost['budget_ratio']:.2f}×), "
              f"p50 {cost['served_p50_ms']:.0f} ms vs {cost['sift_p50_ms']:.0f} ms on {cost['cpu']}")
    print(f"auto serves {record['chosen']['descriptor']}: {record['chosen']['reason']}")


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
