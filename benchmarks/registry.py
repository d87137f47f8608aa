"""Identification at the size of a registry: look-alike bark, another light, the real pre-filter.

    .venv/bin/python benchmarks/registry.py run --gallery G --work W [--sizes 1000,10000]
                     [--descriptors auto,sift] [--prefilters votes,bow] [--test-queries 240]
                     [--novel-queries 220]
    .venv/bin/python benchmarks/registry.py grow --gallery G --work W --size N [--workers 2] [--descriptor auto]
    .venv/bin/python benchmarks/registry.py measure --gallery G --work W --size N --descriptor D [--prefilters votes,bow]
                     [--recalibration-sample 200] [--query-tilts 1.4]
    .venv/bin/python benchmarks/registry.py report W/results/*.json --out docs/eval/registry

G is a gallery of `indexer.pipeline.registry_gallery` (render it first: its `render` step, the
seed in G/manifest.json). W holds one SQLite database that grows from size to size:

1. a vocabulary for the served descriptor's backend, trained on the gallery's validation surfaces
   and its first 100 filler surfaces (never on test or novel surfaces);
2. per size, the gallery enrolled up to N photos through the service's enrollment code
   (`Identifier.enroll_image`, served `auto` descriptor: SIFT with its DeepBark companion rows);
3. per (size, descriptor), in a fresh process, every pre-filter on the same query signatures
   (each query decoded and described once, then searched by each: `Identifier.search_signature`):
   per pre-filter its own calibration as `barkid calibrate` fits it (positives: the validation surfaces' side-lit photos;
   negatives: the novel-validation surfaces), then every test query — a side-lit photo (standard
   or harsh) of an enrolled test surface that was enrolled front-lit — and every never-enrolled
   photo, each sent as a 12 MP JPEG (the crop upscaled to 12 MP: the decode is a phone photo's,
   the detail the render's) to `Identifier.identify`, timed end to end.

Counting: a test query is `right` when the answer is neither novel nor ambiguous and names its
tree first; `recall200` is the share of test queries whose own surface had a photo among the
pre-filter's candidates. A never-enrolled query is `novel` when answered novel. Each measure
prints one line `registry photos=N descriptor=D prefilter=P right=X novel=Y ambiguous=Z
recall200=R p50_ms=P p95_ms=Q rss_mb=M` and writes W/results/<N>-<D>-<P>.json; `run` skips
results already written, so it resumes.

Threshold sources (`measure --recalibration-sample S`): besides the validation-set calibration
above, the threshold the service's own recalibration from the gallery picks
(`indexer.pipeline.recalibration`: S enrolled photos, one per tree, queried against the gallery
without their tree; the validation record as its base), under each precedence (``replace``: the
gallery's own fit; ``raise``: never below the validation one); the same answers decided with
each, one line per source `registry ... threshold_source=T threshold=X min_margin=M right=...
novel=... ambiguous=...` and ``threshold_sources`` in the JSON.

The second look (`measure --query-tilts T`, the service's `BARKID_QUERY_TILTS`): every test and
never-enrolled query that the calibrated threshold answers novel is sent once more through the
service's whole identification (`Identifier.identify_photos`, the 12 MP JPEG, the calibrated
threshold as the service's setting, tilted views when the first look is novel, a view's answer
kept only at a score of at least the threshold and `query_scale.SECOND_LOOK_MIN_SCORE`), and its
answer decided as the first look's; its time replaces the first look's. One line `registry ...
second_look=T right=... novel=... ambiguous=... p50_ms=... p95_ms=... novel_p50_ms=...` and
``second_look`` in the JSON: what the tilted views cost and what they name at registry size.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from indexer.core.imageio import decode_image, encode_jpeg, photo_size  # noqa: E402
from indexer.core.matching import spatial_neighbours  # noqa: E402
from indexer.core.signatures import preset  # noqa: E402
from indexer.pipeline.calibrate import (  # noqa: E402
    DEFAULT_TARGET_FAR,
    VALIDATION_SOURCE,
    margin_from_scores,
    threshold_from_scores,
)
from indexer.pipeline.enroll import train_vocabulary_from  # noqa: E402
from indexer.pipeline.photos import PhotoItem  # noqa: E402
from indexer.pipeline.recalibration import (  # noqa: E402
    GALLERY_SOURCE,
    PRECEDENCES,
    fit,
    gallery_photos,
    impostor_scores,
    sample_photos,
)
from indexer.pipeline.registry_gallery import (  # noqa: E402
    GalleryPlan,
    enroll,
    load_plan,
    photo_path,
    surface_entry,
    surface_name,
)
from indexer.pipeline.selection import portable_text  # noqa: E402
from indexer.serving.backends import resolve_descriptors  # noqa: E402
from indexer.serving.errors import NotReady  # noqa: E402
from indexer.serving.identifier import Identifier, StageTimer  # noqa: E402
from indexer.serving.query_photos import QueryPhoto  # noqa: E402
from indexer.serving.query_scale import parse_tilts  # noqa: E402
from indexer.serving.thresholds import decide  # noqa: E402
from indexer.serving.vocabularies import load_vocabulary, save_vocabulary  # noqa: E402
from indexer.store.database import Store  # noqa: E402
from indexer.store.schema import ImageRecord, Surface, Tree  # noqa: E402

QUERY_PIXELS = 12_000_000
VOCABULARY_FILLER = 100


def machine() -> dict:
    """CPU model, cores and the ISA flags that change the speed of SIFT, FAISS and int8 ONNX."""
    model, flags = platform.processor(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    wanted = ("avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "amx_int8")
    return {"cpu": model, "cores": os.cpu_count(), "isa": [f for f in wanted if f in flags]}


def twelve_mp_jpeg(path: Path) -> bytes:
    """The crop at `path` upscaled to about 12 MP (aspect kept) as a JPEG of quality 90."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    h, w = image.shape[:2]
    factor = (QUERY_PIXELS / (h * w)) ** 0.5
    large = cv2.resize(image, (round(w * factor), round(h * factor)), interpolation=cv2.INTER_CUBIC)
    return encode_jpeg(large, 90)


def open_store(work: Path) -> Store:
    return Store(None, work / "data")


def queries(gallery: Path, plan: GalleryPlan, role: str, limit: int | None = None) -> list[tuple[int, Path]]:
    """(surface index, photo) of every query photo of the role's surfaces."""
    out = []
    for index in plan.role_ranges()[role]:
        entry = surface_entry(gallery, index)
        out += [(index, photo_path(gallery, index, shot)) for shot in entry["queries"]]
    return out[:limit] if limit else out


def ensure_vocabulary(store: Store, gallery: Path, plan: GalleryPlan, descriptor: str) -> str:
    """Train and activate the vocabulary of the descriptor's backend unless the store has one."""
    backend, _ = resolve_descriptors(descriptor, "int8", None)
    try:
        return load_vocabulary(store, backend.model_id).version
    except NotReady:
        pass
    ranges = plan.role_ranges()
    surfaces = list(ranges["validation"]) + list(ranges["filler"])[:VOCABULARY_FILLER]
    items = []
    for index in surfaces:
        entry = surface_entry(gallery, index)
        items += [PhotoItem(photo_path(gallery, index, shot), f"{surface_name(index)}_frame-1", surface_name(index))
                  for shot in entry["enrolled"] + entry["queries"]]
    conf = preset(backend.name)
    vocabulary = train_vocabulary_from(items, backend, conf, k=1000)
    file = store.data_dir / "vocabularies" / f"{vocabulary.version}.npz"
    vocabulary.save(file)
    save_vocabulary(store, vocabulary, path=file, signature_conf=conf)
    return vocabulary.version


def grow(work: Path, gallery: Path, plan: GalleryPlan, size: int, workers: int = 1, descriptor: str = "auto") -> int:
    """Enroll the gallery up to `size` photos with `descriptor` (the served one by default;
    resumes); photos are described on `workers` processes."""
    store = open_store(work)
    try:
        ensure_vocabulary(store, gallery, plan, descriptor)
        identifier = Identifier.open(store, descriptor=descriptor, prefilter="bow")
        return enroll(identifier, plan, gallery, size, workers=workers, descriptor=descriptor)
    finally:
        store.dispose()


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def file_mb(*paths: Path) -> float:
    return round(sum(p.stat().st_size for p in paths if p.exists()) / 2**20, 1)


@dataclass
class Answer:
    """One query through one pre-filter: its two best tree scores and refs, the trees among the
    pre-filter's candidates, its milliseconds end to end."""

    scores: list[float]
    refs: list[str]
    candidate_trees: list[str]  # the trees of the pre-filter's candidates, in its order, once each
    ms: float


def search_all(identifiers: dict[str, Identifier], path: Path, tree_of_image: dict[int, str]) -> dict[str, Answer]:
    """One query photo (as a 12 MP JPEG) through every identifier: decoded and described once by
    the first, then searched by each (`Identifier.search_signature`); each answer's time is the
    shared decode and signature plus its own search."""
    first = next(iter(identifiers.values()))
    data = twelve_mp_jpeg(path)
    timer = StageTimer()
    image = decode_image(data, name=path.name, max_side=first.query_conf.max_side)
    signature, companion = first.maker.signatures(image, None, conf=first.query_conf)
    neighbours = spatial_neighbours(signature.keypoints, first.gv_alpha)
    shared = (time.perf_counter() - timer._start) * 1e3
    answers = {}
    for name, identifier in identifiers.items():
        seen: list[np.ndarray] = []
        choose = identifier._candidates

        def recording(sig, admissible, choose=choose, seen=seen):  # the pre-filter's candidates
            found = choose(sig, admissible)
            seen.append(found[0])
            return found

        identifier._candidates = recording
        tick = time.perf_counter()
        with identifier.blas.limit():
            result = identifier.search_signature(signature, companion, neighbours, photo_size(image), StageTimer(),
                                                 top_k=2)
        ms = shared + (time.perf_counter() - tick) * 1e3
        identifier._candidates = choose
        answers[name] = Answer([c.score for c in result.candidates[:2]], [c.tree_ref for c in result.candidates[:2]],
                               list(dict.fromkeys(tree_of_image.get(int(i), "") for i in (seen[0] if seen else []))),
                               ms)
    return answers


def right_by_condition(tests: list[tuple[int, Path]], misses: list[dict]) -> dict[str, float]:
    """Right-tree rate of the test queries per light condition (standard / harsh side light)."""
    missed = {m["query"].rsplit("/", 1)[-1] + m["query"].split("/")[-2] for m in misses}
    out = {}
    for condition in ("standard", "harsh"):
        names = [p.name + p.parent.name for _, p in tests if p.name.startswith(condition)]
        if names:
            out[condition] = round(sum(n not in missed for n in names) / len(names), 4)
    return out


def two_best(answers: list[Answer]) -> np.ndarray:
    return np.array([(a.scores + [0.0, 0.0])[:2] for a in answers], np.float64).reshape(-1, 2)


def outcomes_of(truths: list[str], got: dict[str, list[Answer]], tests: list[tuple[int, Path]], gallery: Path,
                threshold: float, margin: float) -> dict:
    """The test and never-enrolled queries decided with one threshold and tree margin: right /
    wrong / novel / ambiguous counts, the misses, the never-enrolled outcomes and the rates."""
    outcomes, misses = {"right": 0, "wrong": 0, "novel": 0, "ambiguous": 0}, []
    for truth, answer, (_, path) in zip(truths, got["test"], tests):
        decision = decide(answer.scores, threshold, margin)
        outcome = ("novel" if decision.novel else "ambiguous" if decision.ambiguous
                   else "right" if answer.refs[0] == truth else "wrong")
        outcomes[outcome] += 1
        if outcome != "right":
            misses.append({"query": str(path.relative_to(gallery)), "outcome": outcome,
                           "in_candidates": truth in answer.candidate_trees,
                           "best": list(zip(answer.refs, answer.scores))})
    novel = {"novel": 0, "named": 0, "ambiguous": 0}
    for answer in got["novel"]:
        decision = decide(answer.scores, threshold, margin)
        novel["novel" if decision.novel else "ambiguous" if decision.ambiguous else "named"] += 1
    n_tests, n_novel = max(1, len(got["test"])), max(1, len(got["novel"]))
    return {"threshold": threshold, "min_margin": margin, "right": round(outcomes["right"] / n_tests, 4),
            "novel": round(novel["novel"] / n_novel, 4),
            "ambiguous": round((outcomes["ambiguous"] + novel["ambiguous"]) / (n_tests + n_novel), 4),
            "right_by_condition": right_by_condition(tests, misses), "outcomes": outcomes,
            "novel_outcomes": novel, "misses": misses}


def gallery_thresholds(identifier: Identifier, validation: dict, sample: int) -> dict[str, dict]:
    """The gallery's own recalibration (`indexer.pipeline.recalibration`: `sample` enrolled photos,
    one per tree, queried with their tree left out) from the validation record `validation`
    (with its positives' scores): the fit of each precedence, with the impostors' figures."""
    started = time.perf_counter()
    ids, trees, photos = gallery_photos(identifier.store, identifier.descriptor_model, identifier.vocabulary_version)
    chosen = sample_photos(photos, sample)
    impostors = impostor_scores(identifier, chosen, ids, trees)
    seconds = round(time.perf_counter() - started, 1)
    finite = impostors[~np.isnan(impostors).any(axis=1)]
    figures = {"sample": len(chosen), "seconds": seconds, "impostor_mean": float(finite[:, 0].mean()),
               "impostor_p99": float(np.percentile(finite[:, 0], 99)), "impostor_max": float(finite[:, 0].max())}
    return {f"{GALLERY_SOURCE}-{precedence}": fit(impostors, validation, precedence) | figures
            for precedence in PRECEDENCES}


def second_looks(identifier: Identifier, got: dict[str, list[Answer]], sets: dict[str, list], threshold: float,
                 margin: float, tilts: tuple[float, ...]) -> dict[str, list[Answer]]:
    """`got` with every test and never-enrolled answer that `threshold` and `margin` decide novel
    replaced by the service's whole identification of that photo with the second look's tilted
    views (`query_scale`), timed end to end; the candidates stay the first look's."""
    kept = identifier.threshold_override, identifier.query_tilts, identifier.photo_limits
    identifier.threshold_override, identifier.query_tilts = threshold, tilts
    identifier.photo_limits = None  # the first look was not checked either
    out = {kind: list(answers) for kind, answers in got.items()}
    try:
        for kind in ("test", "novel"):
            novel = [n for n, a in enumerate(got[kind]) if decide(a.scores, threshold, margin).novel]
            for number in tqdm(novel, desc=f"second look {kind}", unit="query", mininterval=10):
                (_, path), answer = sets[kind][number], got[kind][number]
                data = twelve_mp_jpeg(path)
                tick = time.perf_counter()
                result = identifier.identify_photos([QueryPhoto(data, name=path.name)], top_k=2, log=False)
                ms = (time.perf_counter() - tick) * 1e3
                out[kind][number] = Answer([c.score for c in result.candidates[:2]],
                                           [c.tree_ref for c in result.candidates[:2]], answer.candidate_trees, ms)
    finally:
        identifier.threshold_override, identifier.query_tilts, identifier.photo_limits = kept
    return out


def second_look_figures(truths: list[str], got: dict[str, list[Answer]], again: dict[str, list[Answer]],
                        sets: dict[str, list], gallery: Path, threshold: float, margin: float,
                        tilts: tuple[float, ...]) -> dict:
    """What the answers with the second look decide, and their times beside the first look's."""
    decided = outcomes_of(truths, again, sets["test"], gallery, threshold, margin)
    looked = [b.ms for kind in ("test", "novel") for a, b in zip(got[kind], again[kind]) if a is not b]
    latencies = [a.ms for a in again["test"] + again["novel"]]
    return {"tilts": list(tilts), "looked_again": len(looked),
            **{k: decided[k] for k in ("right", "novel", "ambiguous", "right_by_condition", "outcomes",
                                       "novel_outcomes", "misses")},
            "p50_ms": round(percentile(latencies, 50), 1), "p95_ms": round(percentile(latencies, 95), 1),
            "novel_p50_ms": round(percentile([a.ms for a in again["novel"]], 50), 1),
            "first_look_novel_p50_ms": round(percentile([a.ms for a in got["novel"]], 50), 1),
            "looked_again_p50_ms": round(percentile(looked, 50), 1)}


def measure(work: Path, gallery: Path, plan: GalleryPlan, size: int, descriptor: str, prefilters: list[str],
            test_limit: int | None, novel_limit: int | None, recalibration_sample: int = 0,
            query_tilts: tuple[float, ...] = ()) -> list[dict]:
    """One (size, descriptor), every pre-filter on the same query signatures: each calibrated as
    `barkid calibrate` does (its own threshold and tree margin), then every test and
    never-enrolled query decided with them; with `recalibration_sample`, also with the
    thresholds the gallery's own recalibration picks from that many impostors
    (``threshold_sources``)."""
    store = open_store(work)
    identifiers, open_s = {}, {}
    for prefilter in prefilters:
        started = time.perf_counter()
        identifiers[prefilter] = Identifier.open(store, descriptor=descriptor, prefilter=prefilter)
        open_s[prefilter] = round(time.perf_counter() - started, 1)
    images = next(iter(identifiers.values())).status()["images"]
    if images < size:
        raise SystemExit(f"the database holds {images} photos, fewer than {size}: run `grow` first")
    with store.sessionmaker() as session:
        rows = session.query(ImageRecord.id, Tree.external_ref).join(Surface, ImageRecord.surface_id == Surface.id) \
            .join(Tree, Surface.tree_id == Tree.id).all()
    tree_of_image = {int(i): ref for i, ref in rows}
    sets = {"positives": queries(gallery, plan, "validation"), "negatives": queries(gallery, plan, "novel_validation"),
            "test": queries(gallery, plan, "test", test_limit), "novel": queries(gallery, plan, "novel", novel_limit)}
    answers: dict[str, dict[str, list]] = {p: {k: [] for k in sets} for p in prefilters}
    truths = [surface_name(i) for i, _ in sets["test"]]
    for kind, photos in sets.items():
        for _, path in tqdm(photos, desc=f"{size} {descriptor} {kind}", unit="query", mininterval=10):
            for prefilter, answer in search_all(identifiers, path, tree_of_image).items():
                answers[prefilter][kind].append(answer)
    results = []
    for prefilter in prefilters:
        got = answers[prefilter]
        pos, neg = two_best(got["positives"]), two_best(got["negatives"])
        calibration = threshold_from_scores(pos[:, 0], neg[:, 0], DEFAULT_TARGET_FAR)
        margin = margin_from_scores(pos, neg, calibration.threshold, DEFAULT_TARGET_FAR)["min_margin"]
        decided = outcomes_of(truths, got, sets["test"], gallery, calibration.threshold, margin)
        sources = {VALIDATION_SOURCE: {k: v for k, v in decided.items() if k != "misses"}}
        if recalibration_sample:
            validation = calibration.to_dict() | {"min_margin": margin, "positive_scores": pos.tolist()}
            for name, fitted in gallery_thresholds(identifiers[prefilter], validation, recalibration_sample).items():
                chosen = outcomes_of(truths, got, sets["test"], gallery, fitted["threshold"], fitted["min_margin"])
                sources[name] = fitted | {k: v for k, v in chosen.items() if k != "misses"}
        second = None
        if query_tilts:
            again = second_looks(identifiers[prefilter], got, sets, calibration.threshold, margin, query_tilts)
            second = second_look_figures(truths, got, again, sets, gallery, calibration.threshold, margin, query_tilts)
        tests = max(1, len(got["test"]))
        latencies = [a.ms for a in got["test"] + got["novel"]]
        identifier = identifiers[prefilter]
        db = Path(store.url.removeprefix("sqlite:///"))
        results.append({
            "photos": size, "enrolled_photos": images, "descriptor": descriptor, "prefilter": prefilter,
            "vote_space": identifier.vote_space,
            "served_descriptor": identifier.status()["descriptor"],
            **{k: decided[k] for k in ("right", "novel", "ambiguous", "right_by_condition")},
            "recall200": round(sum(t in a.candidate_trees for t, a in zip(truths, got["test"])) / tests, 4),
            "recall_at": {k: round(sum(t in a.candidate_trees[:k] for t, a in zip(truths, got["test"])) / tests, 4)
                          for k in (1, 10, 25, 50, 100, 200)},
            "p50_ms": round(percentile(latencies, 50), 1), "p95_ms": round(percentile(latencies, 95), 1),
            "rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "rss_note": "peak of the process that held every pre-filter of this run",
            "database_mb": file_mb(db, db.with_name(db.name + "-wal")),
            "index_mb": file_mb(store.index_path) if identifier.votes is None
            else file_mb(store.index_path, identifier.votes.path),
            "open_s": open_s[prefilter], "test_queries": len(got["test"]), "novel_queries": len(got["novel"]),
            "outcomes": decided["outcomes"], "novel_outcomes": decided["novel_outcomes"],
            "threshold": calibration.threshold, "min_margin": margin,
            "calibration": {"positives": len(pos), "negatives": len(neg),
                            "false_accept_rate": calibration.false_accept_rate,
                            "true_accept_rate": calibration.true_accept_rate},
            "threshold_sources": sources, "second_look": second,
            "votes": identifier.status()["votes"], "misses": decided["misses"], "machine": machine(),
            "gallery_seed": plan.seed, "command": portable_text(" ".join(sys.argv)),
        })
    store.dispose()
    return results


def second_look_line(r: dict) -> str:
    s = r["second_look"]
    return (f"registry photos={r['photos']} descriptor={r['descriptor']} prefilter={r['prefilter']} "
            f"second_look={','.join(f'{t:g}' for t in s['tilts'])} looked_again={s['looked_again']} "
            f"right={s['right']:.3f} novel={s['novel']:.3f} ambiguous={s['ambiguous']:.3f} p50_ms={s['p50_ms']:.0f} "
            f"p95_ms={s['p95_ms']:.0f} novel_p50_ms={s['novel_p50_ms']:.0f} "
            f"first_look_novel_p50_ms={s['first_look_novel_p50_ms']:.0f}")


def source_lines(r: dict) -> list[str]:
    """One line per threshold source of a result: the threshold and what it decides."""
    return [f"registry photos={r['photos']} descriptor={r['descriptor']} prefilter={r['prefilter']} "
            f"threshold_source={name} threshold={s['threshold']:g} min_margin={s['min_margin']:g} "
            f"right={s['right']:.3f} novel={s['novel']:.3f} ambiguous={s['ambiguous']:.3f}"
            for name, s in r.get("threshold_sources", {}).items()]


def line(r: dict) -> str:
    return (f"registry photos={r['photos']} descriptor={r['descriptor']} prefilter={r['prefilter']} "
            f"right={r['right']:.3f} novel={r['novel']:.3f} ambiguous={r['ambiguous']:.3f} "
            f"recall200={r['recall200']:.3f} p50_ms={r['p50_ms']:.0f} p95_ms={r['p95_ms']:.0f} rss_mb={r['rss_mb']:.0f}")


def report(results: list[Path], out: Path) -> None:
    """A markdown table and one picture (right / novel / recall@200 against gallery size)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted((json.loads(p.read_text()) for p in results),
                  key=lambda r: (r["photos"], r["descriptor"], r["prefilter"]))
    out.parent.mkdir(parents=True, exist_ok=True)
    figure, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharex=True)
    for key, axis in zip(("right", "novel", "recall200"), axes):
        for series in sorted({(r["descriptor"], r["prefilter"]) for r in rows}):
            points = [(r["photos"], r[key]) for r in rows if (r["descriptor"], r["prefilter"]) == series]
            axis.plot(*zip(*points), marker="o", label=f"{series[0]} / {series[1]}")
        axis.set_xscale("log")
        axis.set_ylim(0, 1.02)
        axis.set_title({"right": "right tree (side-lit queries)", "novel": "never-enrolled: novel",
                        "recall200": "recall@200 of the pre-filter"}[key])
        axis.set_xlabel("enrolled photos")
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(out.with_suffix(".png"), dpi=110)
    header = ("| photos | descriptor | pre-filter | right tree | standard side light | harsh side light | novel | "
              "ambiguous | recall@1 | recall@200 | p50 ms | p95 ms | RSS MB | database MB | index MB |\n"
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")

    def cells(r: dict) -> str:
        by = r.get("right_by_condition", {})
        served = r.get("served_descriptor", r["descriptor"])
        name = served if served == r["descriptor"] else f"{r['descriptor']} ({served})"
        return (f"| {r['photos']:,} | {name} | {r['prefilter']} | {r['right']:.3f} | {by.get('standard', float('nan')):.3f} | "
                f"{by.get('harsh', float('nan')):.3f} | {r['novel']:.3f} | {r['ambiguous']:.3f} | "
                f"{r['recall_at']['1']:.3f} | {r['recall200']:.3f} | {r['p50_ms']:.0f} | {r['p95_ms']:.0f} | "
                f"{r['rss_mb']:.0f} | {r['database_mb']:.0f} | {r['index_mb']:.0f} |\n")

    body = "".join(cells(r) for r in rows)
    out.with_suffix(".table.md").write_text(header + body)
    print(header + body)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name in ("run", "measure", "grow"):
        sub = commands.add_parser(name)
        sub.add_argument("--gallery", type=Path, required=True)
        sub.add_argument("--work", type=Path, required=True)
        sub.add_argument("--test-queries", type=int, default=None)
        sub.add_argument("--novel-queries", type=int, default=None)
    run = commands.choices["run"]
    run.add_argument("--sizes", default="1000,10000")
    run.add_argument("--descriptors", default="auto,sift")
    run.add_argument("--prefilters", default="votes,bow")
    run.add_argument("--workers", type=int, default=1, help="processes describing the photos enrolled")
    more = commands.choices["grow"]
    more.add_argument("--size", type=int, required=True)
    more.add_argument("--workers", type=int, default=1)
    more.add_argument("--descriptor", default="auto", help="the descriptor the photos are enrolled with")
    one = commands.choices["measure"]
    one.add_argument("--size", type=int, required=True)
    one.add_argument("--descriptor", required=True)
    one.add_argument("--prefilters", default="votes,bow")
    one.add_argument("--query-tilts", default=None, help="second look's tilted views, as BARKID_QUERY_TILTS")
    one.add_argument("--recalibration-sample", type=int, default=0,
                     help="also decide with the thresholds the gallery's own recalibration picks from this "
                          "many enrolled photos (one per tree) queried as impostors; 0: validation only")
    rep = commands.add_parser("report")
    rep.add_argument("results", type=Path, nargs="+")
    rep.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.command == "report":
        report(args.results, args.out)
        return 0
    plan = load_plan(args.gallery)
    if args.command == "grow":
        enrolled = grow(args.work, args.gallery, plan, args.size, args.workers, args.descriptor)
        print(f"registry: {enrolled} photos enrolled", flush=True)
        return 0
    if args.command == "measure":
        for result in measure(args.work, args.gallery, plan, args.size, args.descriptor, args.prefilters.split(","),
                              args.test_queries, args.novel_queries, args.recalibration_sample,
                              parse_tilts(args.query_tilts)):
            looked = f"-tilts{args.query_tilts.replace(',', '_')}" if result["second_look"] else ""
            target = args.work / "results" / f"{args.size}-{args.descriptor}-{result['prefilter']}{looked}.json"
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(json.dumps(result, indent=1))
            print(line(result), flush=True)
            for text in source_lines(result):
                print(text, flush=True)
            if result["second_look"]:
                print(second_look_line(result), flush=True)
        return 0
    print(json.dumps(machine()), flush=True)
    for size in (int(s) for s in args.sizes.split(",")):
        print(f"registry: growing the gallery to {size} photos", flush=True)
        grow(args.work, args.gallery, plan, size, args.workers)
        for descriptor in args.descriptors.split(","):
            prefilters = args.prefilters.split(",")
            targets = [args.work / "results" / f"{size}-{descriptor}-{p}.json" for p in prefilters]
            if all(t.exists() for t in targets):
                for target in targets:
                    print(line(json.loads(target.read_text())), flush=True)
                continue
            command = [sys.executable, __file__, "measure", "--gallery", str(args.gallery), "--work",
                       str(args.work), "--size", str(size), "--descriptor", descriptor, "--prefilters", args.prefilters]
            for flag, value in (("--test-queries", args.test_queries), ("--novel-queries", args.novel_queries)):
                if value:
                    command += [flag, str(value)]
            subprocess.run(command, check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
