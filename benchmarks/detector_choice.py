"""Retrieval under each detector choice: GV mAP, P@1 and LR mAP of the test photos of one or more
`barkid align` outputs, queried against each other, for detector settings that differ from the
preset in the illumination normalisation (`SignatureConf.normalise`), the contrast threshold,
σ or γ.

Signatures go through `indexer.core.signatures.compute_signatures` (cached on disk per settings),
scores through `indexer.pipeline.evaluation.retrieval`'s `Runner.score` (`score_block`, cached) and
`summarise_scores`, with the service's GV (α = 10, ρ = 0.2, mutual matches) and Lowe's ratio
0.8. The GV cost is timed apart, single-threaded as benchmarks/matching.py does: one distance
table and one GV per comparison, over the first `--timing-queries` queries against every photo.

A choice is "NORMALISE[,contrast=T][,sigma=S][,gamma=N]", e.g. "none", "clahe:2:8",
"divide:16,contrast=0.012", "none,gamma=1000,contrast=0.01".

    python benchmarks/detector_choice.py standard=DATA_A harsh=DATA_B --choice none --choice clahe:2:8
        [--descriptor sift[,deepbark]] [--weights-dir DIR] [--max-surfaces 10] [--cache DIR] [--json FILE]
        [--markdown]   (no --choice: only print --json's figures)
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy is imported: one thread, as the service's GV

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from indexer import MAX_IMAGE_PIXELS  # noqa: E402,F401  (decode limit before cv2)

# isort: split
from indexer.core import matching  # noqa: E402
from indexer.core.signatures import SignatureConf, make_backend, preset  # noqa: E402
from indexer.pipeline.evaluation.conf import EvalConf  # noqa: E402
from indexer.pipeline.evaluation.datasets import load_dataset  # noqa: E402
from indexer.pipeline.evaluation.retrieval import DescriptorSetup, Runner, limit_surfaces, summarise_scores  # noqa: E402
from models.paths import data_root  # noqa: E402

SERVICE_GV = {"gv_alpha": 10, "gv_rho": 0.2, "gv_one_to_one": True}
CHOICE_FIELDS = {"contrast": ("contrast_threshold", float), "sigma": ("sigma", float),
                 "gamma": ("max_keypoints", int)}


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), or what platform knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def choice_conf(descriptor: str, choice: str) -> SignatureConf:
    """The preset of `descriptor` with a choice's settings ("NORMALISE[,key=value...]")."""
    normalise, *pairs = choice.split(",")
    changes: dict = {"normalise": normalise}
    for pair in pairs:
        key, _, value = pair.partition("=")
        if key not in CHOICE_FIELDS:
            raise ValueError(f"choice {choice!r}: unknown setting {key!r}; expected {sorted(CHOICE_FIELDS)}")
        field, kind = CHOICE_FIELDS[key]
        changes[field] = kind(value)
    return preset(descriptor, **changes)


def gv_ms_per_comparison(signatures: list, queries: int, conf: EvalConf) -> float:
    """Median over 3 repeats of the time of one distance table + one GV (ms), the first `queries`
    signatures against all of them (spatial neighbours computed once per photo, as score_block)."""
    neighbours = [matching.spatial_neighbours(s.keypoints, conf.gv_alpha) for s in signatures]
    runs = []
    for _ in range(3):
        started, count = time.perf_counter(), 0
        for qi, q in enumerate(signatures[:queries]):
            for di, d in enumerate(signatures):
                if qi == di:
                    continue
                table = matching.match_table(q.descriptors, d.descriptors)
                matching.geometric_verification(q.keypoints, q.descriptors, d.keypoints, d.descriptors,
                                                conf.gv_alpha, conf.gv_rho, conf.gv_one_to_one, table=table,
                                                neighbours_q=neighbours[qi], neighbours_db=neighbours[di])
                count += 1
        runs.append((time.perf_counter() - started) / max(count, 1) * 1e3)
    return float(np.median(runs))


def run_one(runner: Runner, setup: DescriptorSetup, surfaces: list[str], timing_queries: int) -> dict:
    """Signatures, LR / GV scores and their summaries for one dataset, descriptor and choice."""
    items = runner.dataset.photos_of(surfaces)
    started = time.perf_counter()
    sigs = runner.signatures(setup, items, setup.source)
    signature_s = time.perf_counter() - started
    n = len(sigs)
    started = time.perf_counter()
    scores = runner.score(sigs, sigs, ("lr", "gv"), np.arange(n), desc=f"{setup.name} {setup.source}")
    score_s = time.perf_counter() - started
    ids = np.array([i.surface_id for i in items], object)
    relevant = ids[:, None] == ids[None, :]
    result = {"n_queries": n, "keypoints_mean": float(np.mean([len(s) for s in sigs])),
              "signature_s": round(signature_s, 1), "score_s": round(score_s, 1)}
    for scoring in ("gv", "lr"):
        summary, _ = summarise_scores(scores[scoring], relevant)
        result[scoring] = {"map": summary["map"], "p_at_1": summary["p_at_1"], "auc": summary["auc"]}
    result["gv_ms_per_comparison"] = gv_ms_per_comparison(sigs, timing_queries, runner.conf)
    return result


TABLE_COLUMNS = {
    "keypoints": lambda r: f"{r['keypoints_mean']:.0f}",
    "GV mAP": lambda r: f"{r['gv']['map']:.3f}",
    "GV P@1": lambda r: f"{r['gv']['p_at_1']:.3f}",
    "LR mAP": lambda r: f"{r['lr']['map']:.3f}",
    "GV ms (load average)": lambda r: f"{r['gv_ms_per_comparison']:.2f} ({r['load_average'][0]:.0f})",
}


def markdown_table(runs: list[dict]) -> str:
    """One row per descriptor and choice; each cell holds the datasets' figures "a / b", in the
    order they were given."""
    names = list(dict.fromkeys(r["data"] for r in runs))
    lines = [f"| descriptor | choice ({' / '.join(names)}) | " + " | ".join(TABLE_COLUMNS) + " |",
             "|---|---|" + "---|" * len(TABLE_COLUMNS)]
    for descriptor, choice in dict.fromkeys((r["descriptor"], r["choice"]) for r in runs):
        found = [next((r for r in runs if (r["data"], r["descriptor"], r["choice"]) == (n, descriptor, choice)), None)
                 for n in names]
        cells = [" / ".join("—" if run is None else show(run) for run in found) for show in TABLE_COLUMNS.values()]
        lines.append(f"| {descriptor} | `{choice}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("data", nargs="+", help="NAME=FOLDER of a `barkid align` output")
    parser.add_argument("--choice", action="append", default=[], help="detector choice (repeatable)")
    parser.add_argument("--descriptor", default="sift")
    parser.add_argument("--weights-dir", type=Path, default=None)
    parser.add_argument("--precision", default="int8", choices=("int8", "fp32"))
    parser.add_argument("--split", default="test")
    parser.add_argument("--max-surfaces", type=int, default=10)
    parser.add_argument("--timing-queries", type=int, default=3)
    parser.add_argument("--cache", type=Path, default=data_root() / "detector" / "cache")
    parser.add_argument("--json", type=Path, default=None, help="write (and extend) the figures here")
    parser.add_argument("--quiet", action="store_true")
    parser.add_argument("--markdown", action="store_true", help="print --json's figures as a markdown table")
    args = parser.parse_args(argv)
    figures = json.loads(args.json.read_text()) if args.json and args.json.is_file() else {}
    figures.setdefault("machine", {"cpu": cpu_model(), "cores": os.cpu_count()})
    figures.setdefault("runs", [])
    conf = EvalConf(descriptors=tuple(args.descriptor.split(",")), scorings=("lr", "gv"), split=args.split,
                    precision=args.precision, weights_dir=args.weights_dir, cache_dir=args.cache,
                    progress=not args.quiet, **SERVICE_GV)
    backends = {name: make_backend(name, args.precision, args.weights_dir) for name in conf.descriptors}
    if args.choice:
        print(f"{'data':10s} {'descriptor':10s} {'choice':34s} {'kp':>5s} {'GV mAP':>7s} {'P@1':>6s} "
              f"{'LR mAP':>7s} {'GV ms':>6s}")
    data = []  # (name, folder, runner, surfaces)
    for spec in args.data:
        name, _, folder = spec.partition("=")
        dataset = load_dataset(folder)
        surfaces = limit_surfaces(dataset, dataset.split(args.split), args.max_surfaces, conf.seed)
        data.append((name, folder, Runner(dataset, conf, args.cache), surfaces))
    for choice in args.choice:  # each choice on every dataset before the next choice
        for name, folder, runner, surfaces in data:
            for descriptor in conf.descriptors:
                setup = DescriptorSetup(descriptor, backends[descriptor], choice_conf(descriptor, choice), choice)
                result = run_one(runner, setup, surfaces, args.timing_queries)
                result.update({"data": name, "folder": folder, "descriptor": descriptor, "choice": choice,
                               "surfaces": len(surfaces), "model_id": setup.backend.model_id,
                               "load_average": os.getloadavg()})
                figures["runs"] = [r for r in figures["runs"] if (r["data"], r["descriptor"], r["choice"])
                                   != (name, descriptor, choice)] + [result]
                print(f"{name:10s} {descriptor:10s} {choice:34s} {result['keypoints_mean']:5.0f} "
                      f"{result['gv']['map']:7.3f} {result['gv']['p_at_1']:6.3f} {result['lr']['map']:7.3f} "
                      f"{result['gv_ms_per_comparison']:6.2f}", flush=True)
                if args.json:
                    args.json.write_text(json.dumps(figures, indent=1))
    if args.markdown:
        print(markdown_table(figures["runs"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
