"""What a fusion's companion (sift+deepbark) costs per identification against SIFT alone, and
what each way of making it cheaper keeps of its accuracy, in one run on one database.

    .venv/bin/python benchmarks/fusion_cost.py DATA_DIR [QUERY_PHOTO...] [--gallery G]
                     [--plans full/ort2,full,s10,k150+s10,k150+s10+thread,served] [--repeats 2]
                     [--time-queries 8] [--accuracy] [--test-queries 96] [--novel-queries 40]
                     [--positives 40] [--negatives 40] [--weights-dir DIR] [--out result.json]

DATA_DIR is a service data dir enrolled with the fusion (every photo has both signature rows:
`benchmarks/registry.py` or `benchmarks/service_accuracy.py run --descriptor sift+deepbark`
leave one). SIFT alone reads only its rows, the fusion both: both search the same photos under
the served pre-filter and differ only by what the companion adds.

A plan (`--plans`, joined by "+") is what the companion does per query
(`indexer.serving.companion.CompanionPlan`): ``full`` every keypoint on every candidate, ``kN``
the query's strongest N keypoints only, ``sN`` its GV on SIFT's N best candidates only,
``thread`` described on a thread beside SIFT's search, ``ortT`` onnxruntime on T intra-op
threads (default 1), ``served`` the service's default plan.

Time: each query photo (QUERY_PHOTO upscaled to 4000×3000, or the gallery's first
`--time-queries` test queries at 12 MP, as `benchmarks/registry.py` sends them) goes end to end
through SIFT and then every plan, taking turns, `--repeats` times. Printed: p50 / p95 per stage,
each plan's ratio to SIFT in the same run, the CPU and its ISA flags, and a last line
``fusion_cost sift_p50_ms=X served_p50_ms=Y ratio=R descriptor=D`` for the served plan.

Accuracy (`--accuracy`, needs `--gallery`, a `indexer.pipeline.registry_gallery` gallery whose
photos DATA_DIR enrolled): every query is described once with the full companion and searched
by SIFT and by every plan (a plan's keypoints are the first N of the full companion's: the
network describes each patch alone). Each is calibrated as `barkid calibrate` does (positives:
validation surfaces' side-lit photos; negatives: never-enrolled validation surfaces), then:
right tree of the held-out test queries (side-lit photos of surfaces enrolled front-lit, per
light), never-enrolled test photos answered novel, and the share of SIFT's remaining error a
plan closes, (plan − SIFT) / (1 − SIFT).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from identify import cpu_description, p50_p95, phone_jpeg  # noqa: E402

STAGES = ("decode", "signature", "votes", "bow_search", "load", "gv", "companion", "aggregate", "total")
DEFAULT_PLANS = "full/ort2,full,s10,k150+s10,k150+s10+thread,served"
BUDGET_RATIO = 1.15  # the companion may add at most 15 % to SIFT's identify time


def parse_plan(spec: str):
    """"k150+s10+thread/ort2" -> (CompanionPlan(150, 10, True), onnxruntime threads 2)."""
    from indexer.serving.companion import COMPANION_PLAN, CompanionPlan

    spec, _, ort = spec.partition("/")
    threads = int(ort.removeprefix("ort")) if ort else 1
    if spec == "served":
        return COMPANION_PLAN, threads
    keypoints = shortlist = None
    thread = False
    for token in spec.split("+"):
        if token == "full":
            continue
        if token == "thread":
            thread = True
        elif token[:1] == "k" and token[1:].isdigit():
            keypoints = int(token[1:])
        elif token[:1] == "s" and token[1:].isdigit():
            shortlist = int(token[1:])
        else:
            raise SystemExit(f"unknown plan token {token!r} in {spec!r} (full, kN, sN, thread, /ortT)")
    return CompanionPlan(keypoints, shortlist, thread), threads


class Bench:
    """SIFT alone and the fusion on one database; `use(plan)` switches what the fusion's companion
    does (its plan, and a companion backend whose onnxruntime InferenceSession has that many threads)."""

    def __init__(self, data_dir: Path, weights_dir: Path | None, companion: str = "deepbark") -> None:
        from indexer.core.signatures import OnnxBackend, make_backend
        from indexer.serving.identifier import Identifier
        from indexer.store.database import Store, default_database_url
        from models.runtime import OnnxDescriptor

        self.store = Store(default_database_url(data_dir), data_dir)
        learned = make_backend(companion, "int8", weights_dir)
        self.sift = Identifier.open(self.store, backend=make_backend("sift"))
        self.fused = Identifier.open(self.store, backend=make_backend("sift"), companion=learned)
        missing = self.fused.status()["images_without_companion"]
        if missing:
            self.store.dispose()
            raise SystemExit(f"{missing} photos of {data_dir} have no {companion} signature: not a fused database")
        self._companions = {}
        self._make = lambda threads: OnnxBackend(companion, OnnxDescriptor(learned._descriptor.path, threads=threads),
                                                 patch_mode=learned.patch_mode)

    def use(self, spec: str) -> None:
        plan, threads = parse_plan(spec)
        if threads not in self._companions:
            self._companions[threads] = replace(self.fused.maker, companion=self._make(threads))
        self.fused.maker = self._companions[threads]
        self.fused.companion_plan = plan

    def close(self) -> None:
        self.store.dispose()


def time_plans(bench: Bench, queries: list[bytes], plans: list[str], repeats: int) -> dict:
    """Each query end to end through SIFT, then through each plan, `repeats` times."""
    names = ["sift", *plans]
    timings = {name: {s: [] for s in STAGES} for name in names}
    firsts: dict[str, list] = {name: [] for name in names}
    for _ in range(repeats):
        for data in queries:
            for name in names:
                if name != "sift":
                    bench.use(name)
                identifier = bench.sift if name == "sift" else bench.fused
                result = identifier.identify(data, log=False)
                firsts[name].append(result.candidates[0].tree_ref if result.candidates else None)
                for stage in STAGES:
                    timings[name][stage].append(float(result.timings_ms.get(stage, 0.0)))
    out = {name: {stage: p50_p95(values) for stage, values in stages.items()} for name, stages in timings.items()}
    sift_p50 = out["sift"]["total"]["p50_ms"]
    for name in plans:
        out[name]["ratio_p50"] = out[name]["total"]["p50_ms"] / sift_p50
        out[name]["same_first_tree_as_sift"] = f"{sum(a == b for a, b in zip(firsts[name], firsts['sift']))}/" \
                                               f"{len(firsts['sift'])}"
    return out


def gallery_sets(gallery: Path, tests: int, novel: int, positives: int, negatives: int) -> dict:
    """The registry gallery's query photos by role (`benchmarks/registry.py`'s), first N of each."""
    from registry import queries

    from indexer.pipeline.registry_gallery import load_plan

    plan = load_plan(gallery)
    return {"positives": queries(gallery, plan, "validation", positives),
            "negatives": queries(gallery, plan, "novel_validation", negatives),
            "test": queries(gallery, plan, "test", tests), "novel": queries(gallery, plan, "novel", novel)}


def search_once(bench: Bench, path: Path, plans: list[str]) -> dict[str, tuple[list[float], list[str]]]:
    """One query photo (12 MP JPEG) described once with the full companion, searched by SIFT and by
    every plan: name -> (two best scores, their trees)."""
    from registry import twelve_mp_jpeg

    from indexer.core.imageio import decode_image, photo_size
    from indexer.core.matching import spatial_neighbours
    from indexer.core.signatures import Signature
    from indexer.serving.identifier import StageTimer

    bench.use("full")
    fused = bench.fused
    image = decode_image(twelve_mp_jpeg(path), name=path.name, max_side=fused.query_conf.max_side)
    signature, companion = fused.maker.signatures(image, None, conf=fused.query_conf)
    neighbours = spatial_neighbours(signature.keypoints, fused.gv_alpha)
    answers, done = {}, {}
    for name in ["sift", *plans]:
        identifier, described, key = bench.sift, None, None
        if name != "sift":  # plans that differ only by threads score alike: searched once
            plan = parse_plan(name)[0]
            key = (plan.keypoints, plan.shortlist)
            if key in done:
                answers[name] = done[key]
                continue
            bench.use(name)
            identifier, n = fused, plan.keypoints
            described = Signature(companion.keypoints[:n], companion.descriptors[:n], None, companion.descriptor_model)
        with identifier.blas.limit():
            result = identifier.search_signature(signature, described, neighbours, photo_size(image), StageTimer(),
                                                 top_k=2)
        answers[name] = done[key] = ([c.score for c in result.candidates[:2]], [c.tree_ref for c in result.candidates[:2]])
    return answers


def decide_all(answers: dict[str, list], truths: list[str], conditions: list[str]) -> dict:
    """Per name: calibrated on positives / negatives (`barkid calibrate`'s rule), then the test
    queries' right-tree rate (in all and per light) and the never-enrolled photos' novel rate."""
    from indexer.pipeline.calibrate import DEFAULT_TARGET_FAR, margin_from_scores, threshold_from_scores
    from indexer.serving.thresholds import decide

    def two(rows):
        return np.array([(scores + [0.0, 0.0])[:2] for scores, _ in rows], np.float64).reshape(-1, 2)

    out = {}
    for name, got in answers.items():
        pos, neg = two(got["positives"]), two(got["negatives"])
        calibration = threshold_from_scores(pos[:, 0], neg[:, 0], DEFAULT_TARGET_FAR)
        margin = margin_from_scores(pos, neg, calibration.threshold, DEFAULT_TARGET_FAR)["min_margin"]
        right = []
        for truth, (scores, refs) in zip(truths, got["test"]):
            decision = decide(scores, calibration.threshold, margin)
            right.append(not decision.novel and not decision.ambiguous and refs[0] == truth)
        novel = [decide(scores, calibration.threshold, margin).novel for scores, _ in got["novel"]]
        by_light = {c: round(float(np.mean([r for r, k in zip(right, conditions) if k == c])), 4)
                    for c in sorted(set(conditions))}
        out[name] = {"right": round(float(np.mean(right)), 4), "right_by_light": by_light,
                     "novel": round(float(np.mean(novel)), 4) if novel else None,
                     "threshold": calibration.threshold, "min_margin": margin,
                     "first_tree_right": round(float(np.mean([bool(refs) and refs[0] == t for t, (_, refs)
                                                              in zip(truths, got["test"])])), 4)}
    sift = out["sift"]["right"]
    for name in answers:
        if name != "sift":
            out[name]["share_of_sift_error"] = round((out[name]["right"] - sift) / (1 - sift), 4) if sift < 1 else None
    return out


def accuracy(bench: Bench, sets: dict, plans: list[str]) -> dict:
    """Every gallery query through SIFT and each plan (`search_once`), decided (`decide_all`)."""
    from registry import surface_name
    from tqdm import tqdm

    answers: dict[str, dict[str, list]] = {name: {kind: [] for kind in sets} for name in ["sift", *plans]}
    for kind, photos in sets.items():
        for _, path in tqdm(photos, desc=f"accuracy {kind}", unit="query", mininterval=10):
            for name, answer in search_once(bench, path, plans).items():
                answers[name][kind].append(answer)
    truths = [surface_name(i) for i, _ in sets["test"]]
    conditions = [p.name.split("-")[0] for _, p in sets["test"]]
    result = decide_all(answers, truths, conditions)
    result["queries"] = {kind: len(photos) for kind, photos in sets.items()}
    return result


def print_time(result: dict, plans: list[str]) -> None:
    names = ["sift", *plans]
    print("| stage, p50 / p95 ms | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for stage in STAGES:
        cells = [f"{result[n][stage]['p50_ms']:.0f} / {result[n][stage]['p95_ms']:.0f}" for n in names]
        print(f"| {stage} | " + " | ".join(cells) + " |")
    print("| ratio p50 | 1.00 | " + " | ".join(f"{result[n]['ratio_p50']:.2f}" for n in plans) + " |")


def print_accuracy(result: dict, plans: list[str]) -> None:
    print(f"queries: {result['queries']}")
    print("| plan | right tree | by light | novel | share of SIFT's error closed |")
    print("|---|---|---|---|---|")
    for name in ["sift", *plans]:
        r = result[name]
        light = ", ".join(f"{k} {v:.3f}" for k, v in r["right_by_light"].items())
        share = r.get("share_of_sift_error")
        print(f"| {name} | {r['right']:.3f} | {light} | {r['novel']:.3f} | {'' if share is None else f'{share:+.2f}'} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("data_dir", type=Path)
    parser.add_argument("photos", nargs="*", type=Path)
    parser.add_argument("--gallery", type=Path, help="the registry gallery DATA_DIR enrolled (queries from it)")
    parser.add_argument("--plans", default=DEFAULT_PLANS)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--time-queries", type=int, default=8)
    parser.add_argument("--accuracy", action="store_true")
    parser.add_argument("--test-queries", type=int, default=96)
    parser.add_argument("--novel-queries", type=int, default=40)
    parser.add_argument("--positives", type=int, default=40)
    parser.add_argument("--negatives", type=int, default=40)
    parser.add_argument("--weights-dir", type=Path)
    parser.add_argument("--companion", default="deepbark", choices=["deepbark", "squeezebark"])
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    plans = [p for p in args.plans.split(",") if p]
    for spec in plans:
        parse_plan(spec)
    if not args.photos and args.gallery is None:
        parser.error("name QUERY_PHOTOs or a --gallery to take them from")
    if args.accuracy and args.gallery is None:
        parser.error("--accuracy needs --gallery")
    result = {"cpu": cpu_description(), "cpus": os.cpu_count(), "load_average_start": os.getloadavg(),
              "data_dir": str(args.data_dir), "plans": plans, "repeats": args.repeats, "command": " ".join(sys.argv)}
    bench = Bench(args.data_dir, args.weights_dir, args.companion)
    try:
        result["companion_model"] = bench.fused.maker.companion_model
        result["candidates_searched"] = int(min(bench.fused.candidates, bench.fused.status()["indexed_images"]))
        result["prefilter"] = bench.fused.prefilter
        if args.photos:
            scratch = Path(tempfile.mkdtemp(prefix="fusion-cost-"))
            queries = [phone_jpeg(p, scratch / f"{i}-{p.stem}.jpg") for i, p in enumerate(args.photos)]
        else:
            from registry import twelve_mp_jpeg

            tests = gallery_sets(args.gallery, args.time_queries, 0, 0, 0)["test"]
            queries = [twelve_mp_jpeg(p) for _, p in tests]
        result["queries"] = len(queries)
        result["time"] = time_plans(bench, queries, plans, args.repeats)
        if args.accuracy:
            sets = gallery_sets(args.gallery, args.test_queries, args.novel_queries, args.positives, args.negatives)
            result["accuracy"] = accuracy(bench, sets, plans)
    finally:
        bench.close()
    result["load_average_end"] = os.getloadavg()
    return report(result, plans, args.out)


def report(result: dict, plans: list[str], out: Path | None) -> int:
    """Print the tables and the last line; write the JSON result (what `barkid select --fusion-cost` reads)."""
    print(f"CPU: {result['cpu']['model']}; {result['cpus']} CPUs; ISA: {' '.join(result['cpu']['isa'])}; "
          f"load {result['load_average_start'][0]:.1f} → {result['load_average_end'][0]:.1f}")
    print(f"{result['queries']} queries × {result['repeats']}, {result['candidates_searched']} candidates "
          f"({result['prefilter']}); companion {result['companion_model']}")
    print_time(result["time"], plans)
    if "accuracy" in result:
        print_accuracy(result["accuracy"], plans)
    served = "served" if "served" in plans else plans[-1]
    sift_p50, served_p50 = result["time"]["sift"]["total"]["p50_ms"], result["time"][served]["total"]["p50_ms"]
    result["summary"] = {"sift_p50_ms": sift_p50, "served_p50_ms": served_p50, "ratio": served_p50 / sift_p50,
                         "budget_ratio": BUDGET_RATIO, "served_plan": served,
                         "companion_plan": vars(parse_plan(served)[0]) | {"onnx_threads": parse_plan(served)[1]},
                         "descriptor": f"sift+{result['companion_model'].split('-')[0]}"}
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1))
    s = result["summary"]
    print(f"fusion_cost sift_p50_ms={sift_p50:.0f} served_p50_ms={served_p50:.0f} ratio={s['ratio']:.2f} "
          f"descriptor={s['descriptor']}")
    return 0 if np.isfinite(s["ratio"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
