"""The descriptor backends a service runs (`resolve_descriptors`: SIFT, a learned model, or a
fusion "sift+deepbark" of SIFT and a companion), how ``auto`` picks them (`auto_choice`, from the
evaluation record `models/weights/selection.json`), and their rows in the models table."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import models
from indexer.core.signatures import DescriptorBackend, OnnxBackend, make_backend
from indexer.store.database import Store, insert_if_absent
from indexer.store.schema import ModelRecord, utcnow

log = logging.getLogger(__name__)

# What `auto` falls back to, and what every candidate must beat (docs/decisions/auto-selection.md).
BASELINE_DESCRIPTOR = "sift"
# The held-out test conditions a learned descriptor must lead SIFT under, all of them.
SELECTION_CONDITIONS = ("standard", "harsh", "held_out_family")
# Conditions a candidate must also lead under once the record measured them (bark of a renderer
# that no training, vocabulary or choice saw).
OPTIONAL_CONDITIONS = ("held_out_generator",)
CONDITION_WORDS = {"standard": "on standard light", "harsh": "under harsh light",
                   "held_out_family": "on a bark family held out of training",
                   "held_out_generator": "on bark of a generator held out of training"}
SELECTION_FILE = "selection.json"
SHIPPED_WEIGHTS_DIR = Path(models.__file__).resolve().parent / "weights"
# The fusions a service can serve: SIFT's signature (BoW, index) with a learned companion
# described at the same keypoints, scored by the sum of both GV counts (docs/decisions/served-fusion.md).
FUSIONS = ("sift+deepbark", "sift+squeezebark")


@dataclass(frozen=True)
class DescriptorChoice:
    """The descriptor a setting resolves to and why (what /readyz shows)."""

    descriptor: str
    reason: str
    model_id: str | None = None  # the learned model the evidence is for (None for SIFT)


def _condition_words(name: str, entry: dict[str, Any]) -> str:
    words = CONDITION_WORDS.get(name, f"under {name}")
    family = entry.get("family")
    return f"on the held-out {family} family" if name == "held_out_family" and family else words


DEFAULT_TIME_BUDGET_MS = 500.0  # p50 of one 12 MP identification at registry size, 2 cores
# The most a fusion's companion may add to SIFT's identify time, as a ratio (same run, same machine).
DEFAULT_BUDGET_RATIO = 1.15


def share_of_error(ours: float, sift: float) -> float:
    """The share of SIFT's remaining error a candidate closes: (ours − sift) / (1 − sift), both
    from the same run and scoring (> 0: a lead; SIFT at 1.0 leaves nothing to close)."""
    return (float(ours) - float(sift)) / max(1.0 - float(sift), 1e-9)


def judged_conditions(record: dict[str, Any]) -> tuple[str, ...]:
    """The conditions `auto_choice` judges on: `SELECTION_CONDITIONS`, and each of
    `OPTIONAL_CONDITIONS` that the record measured (a run, or a candidate's figure)."""
    runs = record.get("runs") if isinstance(record.get("runs"), dict) else {}
    candidates = record.get("candidates") if isinstance(record.get("candidates"), dict) else {}
    measured = set(runs) | {c for e in candidates.values() if isinstance(e, dict)
                            and isinstance(e.get("conditions"), dict) for c in e["conditions"]}
    return SELECTION_CONDITIONS + tuple(c for c in OPTIONAL_CONDITIONS if c in measured)


def registry_figures(record: dict[str, Any], name: str) -> dict[str, Any] | None:
    """What the record's registry section (`barkid select --registry`) measured of `name` at the
    largest gallery where SIFT was measured beside it (one gallery, the served pre-filter), None
    when there is no section or no such gallery. {"descriptor", "photos", "right", "sift_right",
    "p50_ms", "sift_p50_ms", "time_budget_ms", "within_budget", "target_photos",
    "target_size_measured"}; `name` may be SIFT itself."""
    registry = record.get("registry") if isinstance(record, dict) else None
    if not isinstance(registry, dict):
        return None
    sizes = registry.get("sizes")
    if not isinstance(sizes, dict):  # a section of one size only
        sizes = {str(registry.get("photos")): registry.get("descriptors")}
    both = []
    for photos, rows in sizes.items():
        if not isinstance(rows, dict) or not isinstance(rows.get(name), dict):
            continue
        if not isinstance(rows.get(BASELINE_DESCRIPTOR), dict):
            continue
        try:
            both.append((int(photos), float(rows[name]["right"]), float(rows[BASELINE_DESCRIPTOR]["right"]),
                         float(rows[name]["p50_ms"]), float(rows[BASELINE_DESCRIPTOR]["p50_ms"])))
        except (KeyError, TypeError, ValueError):
            continue
    if not both:
        return None
    photos, right, sift_right, p50, sift_p50 = max(both)
    budget = float(registry.get("time_budget_ms") or DEFAULT_TIME_BUDGET_MS)
    targets = registry.get("targets") if isinstance(registry.get("targets"), dict) else {}
    target_photos = targets.get("photos")
    return {"descriptor": name, "photos": photos, "right": right, "sift_right": sift_right, "p50_ms": p50,
            "sift_p50_ms": sift_p50, "time_budget_ms": budget, "within_budget": p50 <= budget,
            "target_photos": target_photos, "vote_space": registry.get("vote_space") or "raw",
            "target_size_measured": None if target_photos is None else photos >= int(target_photos)}


def registry_words(figures: dict[str, Any]) -> str:
    """`registry_figures` in words (what auto's reason and /readyz say)."""
    name, sift = figures["descriptor"], BASELINE_DESCRIPTOR
    beside = "" if name == sift else f" ({sift} {figures['sift_right']:.3f})"
    words = "within" if figures["within_budget"] else "over"
    text = (f"among {figures['photos']} registry photos {name} finds the right tree for {figures['right']:.3f} of "
            f"queries under another light{beside}, p50 {figures['p50_ms']:.0f} ms, {words} the "
            f"{figures['time_budget_ms']:.0f} ms time budget")
    if figures.get("target_size_measured") is False:
        text += f" ({figures['target_photos']} photos not measured)"
    if figures.get("vote_space") == "raw" and name.split("+")[0] == "sift":  # SIFT's rows now vote as RootSIFT
        text += "; measured with SIFT's votes as stored (raw-votes), not in the RootSIFT space served"
    return text


def registry_verdict(record: dict[str, Any], name: str) -> tuple[str | None, str | None]:
    """(why the record's registry section rules `name` out or None, what it says of `name` there
    or None when there is no section: a record from before registry-size measurements). At the
    largest gallery measured beside SIFT (`registry_figures`), `name` must find the right tree at
    least as often as SIFT, and answer within the time budget (p50) whenever SIFT does; its p50 is
    stated against the budget either way.

    record["registry"]: {"photos", "time_budget_ms", "targets", "sizes": {photos: {name: {"right":
    float, "p50_ms": float, ...}}}} (`indexer.pipeline.selection.read_registry`)."""
    if not isinstance(record.get("registry"), dict):
        return None, None
    figures = registry_figures(record, name)
    if figures is None:
        return f"{name} was not measured beside {BASELINE_DESCRIPTOR} at registry size", None
    photos, sift = figures["photos"], BASELINE_DESCRIPTOR
    if figures["right"] < figures["sift_right"]:
        return (f"{name} finds the right tree less often than {sift} among {photos} registry photos "
                f"({figures['right']:.3f} vs {figures['sift_right']:.3f}; p50 {figures['p50_ms']:.0f} ms against the "
                f"{figures['time_budget_ms']:.0f} ms time budget)"), None
    if not figures["within_budget"] and figures["sift_p50_ms"] <= figures["time_budget_ms"]:
        return (f"{name} is over the {figures['time_budget_ms']:.0f} ms time budget among {photos} registry photos "
                f"(p50 {figures['p50_ms']:.0f} ms; {sift} {figures['sift_p50_ms']:.0f} ms)"), None
    return None, registry_words(figures)


def cost_verdict(record: dict[str, Any], name: str) -> tuple[str | None, str | None]:
    """(why the record's fusion cost rules `name` out or None, what it says of the cost or None).
    record["cost"] (`benchmarks/fusion_cost.py` through `barkid select --fusion-cost`):
    {"descriptor", "ratio", "budget_ratio", "sift_p50_ms", "served_p50_ms", "time_budget_ms"}.
    A ratio over its budget is stated, not ruled out (no companion plan gets under it on every
    machine); a p50 over the time budget while SIFT's is within rules the fusion out."""
    cost = record.get("cost")
    if not isinstance(cost, dict) or cost.get("descriptor") != name:
        return None, None
    try:
        ratio, budget = float(cost["ratio"]), float(cost.get("budget_ratio") or DEFAULT_BUDGET_RATIO)
        p50, sift_p50 = float(cost["served_p50_ms"]), float(cost["sift_p50_ms"])
        time_budget = float(cost.get("time_budget_ms") or DEFAULT_TIME_BUDGET_MS)
    except (KeyError, TypeError, ValueError):
        return None, f"{name}'s cost record is incomplete"
    if p50 > time_budget >= sift_p50:
        return (f"{name} is over the {time_budget:.0f} ms time budget (p50 {p50:.0f} ms; "
                f"{BASELINE_DESCRIPTOR} {sift_p50:.0f} ms)"), None
    words = "within" if ratio <= budget else "over"
    return None, f"it costs {ratio:.2f}× {BASELINE_DESCRIPTOR}'s identify time, {words} the {budget:.2f}× budget"


def _shares(name: str, entry: dict[str, Any], conditions: tuple[str, ...],
            minimum: dict[str, Any]) -> tuple[dict[str, float] | None, str | None]:
    """({condition: share of SIFT's error closed}, None) when `name` leads under every condition
    by more than the record's minimum share there (0 by default), else (None, why not)."""
    measured_at = entry.get("conditions") if isinstance(entry.get("conditions"), dict) else {}
    shares: dict[str, float] = {}
    for condition in conditions:
        measured = measured_at.get(condition)
        if not isinstance(measured, dict):
            return None, f"{name} was not measured {CONDITION_WORDS[condition]}"
        ours, theirs = measured.get("map"), measured.get("sift_map")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (ours, theirs)):
            return None, f"{name} has no GV mAP beside sift's {CONDITION_WORDS[condition]}"
        share, least = share_of_error(ours, theirs), float(minimum.get(condition) or 0.0)
        if not ours > theirs:
            return None, f"{name} does not lead sift {_condition_words(condition, measured)} ({ours:.3f} vs {theirs:.3f})"
        if not share > least:
            return None, (f"{name} closes {share:.0%} of sift's remaining error {_condition_words(condition, measured)}, "
                          f"not more than {least:.0%} ({ours:.3f} vs {theirs:.3f})")
        shares[condition] = share
    return shares, None


def auto_choice(record: dict[str, Any] | None) -> DescriptorChoice:
    """The rule of ``auto``: a learned descriptor (or a fusion) is served only when it closes a
    share of SIFT's remaining error, (its GV mAP − SIFT's) / (1 − SIFT's) from the same run, above
    the record's minimum (``min_share_of_error``, 0 where it names none) under every condition of
    `judged_conditions`; of several such, the one with the largest smallest share — and, where
    the record measured the registry size or the fusion's cost, one that `registry_verdict` and
    `cost_verdict` do not rule out. Otherwise SIFT — also when there is no record, or a
    condition, a figure or SIFT's figure is missing from it.

    record: the selection record (`indexer.pipeline.selection` writes it):
    {"candidates": {name: {"model_id": str, "conditions": {condition: {"map": float,
    "sift_map": float, ...}}}}, "min_share_of_error": {condition: float}, "registry", "cost"}."""
    if not record:
        return DescriptorChoice(BASELINE_DESCRIPTOR, f"no selection record: {BASELINE_DESCRIPTOR} by default")
    candidates = record.get("candidates")
    if not isinstance(candidates, dict) or not candidates:
        return DescriptorChoice(BASELINE_DESCRIPTOR, f"the selection record lists no candidate: {BASELINE_DESCRIPTOR}")
    conditions = judged_conditions(record)
    minimum = record.get("min_share_of_error") if isinstance(record.get("min_share_of_error"), dict) else {}
    leaders: list[tuple[float, str, str | None, dict[str, float], list[str]]] = []
    failures: list[str] = []
    for name in sorted(candidates):
        entry = candidates[name] if isinstance(candidates[name], dict) else {}
        shares, failure = _shares(name, entry, conditions, minimum)
        said: list[str] = []
        if shares is not None:
            out_at_size, at_size = registry_verdict(record, name)
            ruled_out, cost = cost_verdict(record, name)
            failure = out_at_size or ruled_out
            said = [words for words in (at_size, cost) if words]
        if failure is not None:
            failures.append(failure)
            continue
        leaders.append((min(shares.values()), name, entry.get("model_id"), shares, said))
    if not leaders:
        sift_at_size = registry_figures(record, BASELINE_DESCRIPTOR)
        return DescriptorChoice(BASELINE_DESCRIPTOR, "; ".join(
            failures + ([] if sift_at_size is None else [f"{BASELINE_DESCRIPTOR}: {registry_words(sift_at_size)}"])))
    least, name, model_id, shares, said = max(leaders, key=lambda t: (t[0], t[1]))
    closed = ", ".join(f"{condition.replace('held_out_', 'held-out ')} {share:.0%}" for condition, share in shares.items())
    return DescriptorChoice(name, f"{name} leads sift under every selection condition, closing this share of "
                                  f"sift's remaining error: {closed} (smallest {least:.0%})"
                                  + "".join(f"; {words}" for words in said), model_id)


def load_selection(weights_dir: Path | None = None) -> dict[str, Any] | None:
    """The selection record of `weights_dir` (default: the shipped weights), None when it is
    missing or not a JSON object (logged)."""
    path = Path(weights_dir if weights_dir is not None else SHIPPED_WEIGHTS_DIR) / SELECTION_FILE
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        log.warning("%s is unreadable (%s): auto serves %s", path, error, BASELINE_DESCRIPTOR)
        return None
    return record if isinstance(record, dict) else None


def choose_descriptor(descriptor: str = "auto", weights_dir: Path | None = None) -> DescriptorChoice:
    """What the ``descriptor`` setting serves and why: ``auto`` by `auto_choice` on the selection
    record, any other name as named."""
    if descriptor != "auto":
        return DescriptorChoice(descriptor, f"{descriptor} named by the descriptor setting")
    return auto_choice(load_selection(weights_dir))


class ServedDescriptors(NamedTuple):
    """What an identifier serves: `backend` (its signature carries the BoW and feeds the index)
    and `companion` (None, or a learned model described at the backend's keypoints)."""

    backend: DescriptorBackend
    companion: DescriptorBackend | None = None

    @property
    def learned(self) -> DescriptorBackend:
        """The learned part the selection record's evidence is about (the companion of a fusion)."""
        return self.companion if self.companion is not None else self.backend


def split_descriptor(name: str) -> tuple[str, str | None]:
    """"sift+deepbark" -> ("sift", "deepbark"); "deepbark" -> ("deepbark", None). Raises
    ValueError for a fusion not in `FUSIONS`."""
    if "+" not in name:
        return name, None
    if name not in FUSIONS:
        raise ValueError(f"unknown fusion {name!r}; expected one of {FUSIONS}")
    backend, companion = name.split("+", 1)
    return backend, companion


def resolve_descriptors(descriptor: str = "auto", precision: str = "int8",
                        weights_dir: Path | None = None) -> ServedDescriptors:
    """The backends of a descriptor setting (a name, a fusion of `FUSIONS`, or ``auto`` as
    `choose_descriptor` says). When ``auto`` picks a learned model (or a fusion) whose learned
    model id is not the one the record measured (other weights or precision), the evidence is not
    about it: SIFT.

    Raises `signatures.BackendUnavailable` when a learned model's weights are missing."""
    choice = choose_descriptor(descriptor, weights_dir)
    name, companion_name = split_descriptor(choice.descriptor)
    served = ServedDescriptors(make_backend(name, precision, weights_dir),
                               None if companion_name is None else make_backend(companion_name, precision, weights_dir))
    if descriptor == "auto" and choice.model_id is not None and served.learned.model_id != choice.model_id:
        log.warning("the selection record measured %s, not %s: auto serves %s",
                    choice.model_id, served.learned.model_id, BASELINE_DESCRIPTOR)
        return ServedDescriptors(make_backend(BASELINE_DESCRIPTOR, precision, weights_dir))
    return served


def resolve_backend(descriptor: str = "auto", precision: str = "int8",
                    weights_dir: Path | None = None) -> DescriptorBackend:
    """The backend of `resolve_descriptors` (the one whose signature carries the BoW)."""
    return resolve_descriptors(descriptor, precision, weights_dir).backend


def served_selection(descriptor: str, served_model_id: str, weights_dir: Path | None = None) -> str:
    """Why the setting `descriptor` serves `served_model_id` (the learned model of what
    `resolve_descriptors` chose: a fusion's companion), in words for /readyz."""
    choice = choose_descriptor(descriptor, weights_dir)
    if descriptor == "auto" and choice.model_id is not None and choice.model_id != served_model_id:
        return (f"the selection record measured {choice.model_id}, not the {choice.descriptor} "
                f"weights present: {BASELINE_DESCRIPTOR}")
    return choice.reason


def register_model(store: Store, backend: DescriptorBackend) -> None:
    """Record the backend's descriptor model in the models table (once per name/precision/hash).

    Learned models (`OnnxBackend`): the ONNX file's sha256, precision and path; hand-crafted ones:
    precision "none" and the model id's version part in place of a hash."""
    descriptor = backend._descriptor if isinstance(backend, OnnxBackend) else None
    sha = getattr(descriptor, "sha256", None) or str(backend.model_id).split(":", 1)[-1]
    precision = getattr(descriptor, "precision", None) or "none"
    path = getattr(descriptor, "path", None)
    with store.session() as session:
        insert_if_absent(session, ModelRecord,
                         [ModelRecord.name, ModelRecord.precision, ModelRecord.sha256],
                         name=backend.name, precision=str(precision), sha256=str(sha)[:64],
                         path=str(path) if path is not None else None, created=utcnow())
