"""What serving a fusion (sift+deepbark) costs per identification against SIFT alone, in one run
on one database, per stage, for 12 MP phone photos.

    .venv/bin/python benchmarks/fusion_cost.py DATA_DIR QUERY_PHOTO... [--repeats 3]
                     [--weights-dir DIR] [--companion deepbark] [--out result.json]

DATA_DIR is a service data dir enrolled with the fusion (every photo has both signature rows:
`benchmarks/service_accuracy.py run --descriptor sift+deepbark` leaves one). Both identifiers open
it: SIFT alone reads only the SIFT rows, the fusion both; so both search the same photos, get
the same BoW candidates (min(200, enrolled)) and differ only by what the fusion adds: the
learned descriptors of the query's keypoints, and GV of them on every candidate. Each
QUERY_PHOTO is upscaled to 4000×3000 and JPEG-encoded as a phone does (`identify.phone_jpeg`);
the two identifiers take turns on each query, `--repeats` times. Printed: p50 / p95 per stage and
in total for both, the fusion's extra milliseconds and the ratio, and the CPU and its ISA flags.

GV works on the candidates, not on the database: with ≥ 200 enrolled photos the GV stages cost
what they cost at 100k photos, where the BoW search adds ≈ 8 ms to both
(docs/eval/identify_at_scale.md). So the fusion's p50 at 100k is about SIFT's p50 there plus
the extra measured here.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from identify import cpu_description, p50_p95, phone_jpeg  # noqa: E402

STAGES = ("decode", "signature", "bow_search", "votes", "load", "gv", "aggregate", "total")


def measure(data_dir: Path, photos: list[Path], repeats: int, weights_dir: Path | None, companion: str) -> dict:
    from indexer.core.signatures import make_backend
    from indexer.serving.identifier import Identifier
    from indexer.store.database import Store, default_database_url

    store = Store(default_database_url(data_dir), data_dir)
    try:
        sift = Identifier.open(store, backend=make_backend("sift"))
        fused = Identifier.open(store, backend=make_backend("sift"),
                                companion=make_backend(companion, "int8", weights_dir))
        missing = fused.status()["images_without_companion"]
        if missing:
            raise SystemExit(f"{missing} photos of {data_dir} have no {companion} signature: not a fused database")
        scratch = Path(tempfile.mkdtemp(prefix="fusion-cost-"))
        queries = [phone_jpeg(p, scratch / f"{i}-{p.stem}.jpg") for i, p in enumerate(photos)]
        timings: dict[str, dict[str, list[float]]] = {"sift": {s: [] for s in STAGES},
                                                      "fusion": {s: [] for s in STAGES}}
        agree = 0
        for _ in range(repeats):
            for data in queries:
                answers = {}
                for name, identifier in (("sift", sift), ("fusion", fused)):
                    result = identifier.identify(data, log=False)
                    answers[name] = result.best.tree_id if result.best else None
                    for stage in STAGES:
                        timings[name][stage].append(float(result.timings_ms.get(stage, 0.0)))
                agree += answers["sift"] == answers["fusion"]
        out = {name: {stage: p50_p95(values) for stage, values in stages.items()}
               for name, stages in timings.items()}
        out["extra_ms_p50"] = out["fusion"]["total"]["p50_ms"] - out["sift"]["total"]["p50_ms"]
        out["ratio_p50"] = out["fusion"]["total"]["p50_ms"] / out["sift"]["total"]["p50_ms"]
        out["same_first_tree"] = f"{agree}/{repeats * len(queries)}"
        out["candidates_searched"] = int(min(fused.candidates, fused.index.ntotal))
        out["companion_model"] = fused.maker.companion_model
        return out
    finally:
        store.dispose()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("data_dir", type=Path)
    parser.add_argument("photos", nargs="+", type=Path)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--weights-dir", type=Path)
    parser.add_argument("--companion", default="deepbark", choices=["deepbark", "squeezebark"])
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    result = {"cpu": cpu_description(), "cpus": os.cpu_count(), "load_average_start": os.getloadavg(),
              "data_dir": str(args.data_dir), "queries": len(args.photos), "repeats": args.repeats}
    result |= measure(args.data_dir, args.photos, args.repeats, args.weights_dir, args.companion)
    result["load_average_end"] = os.getloadavg()
    print(f"CPU: {result['cpu']['model']}; {result['cpus']} CPUs; ISA: {' '.join(result['cpu']['isa'])}; "
          f"load {result['load_average_start'][0]:.1f} → {result['load_average_end'][0]:.1f}")
    print(f"{len(args.photos)} photos × {args.repeats}, {result['candidates_searched']} candidates; "
          f"same first tree {result['same_first_tree']}")
    print("| stage | sift p50 / p95 ms | fusion p50 / p95 ms |")
    print("|---|---|---|")
    for stage in STAGES:
        s, f = result["sift"][stage], result["fusion"][stage]
        print(f"| {stage} | {s['p50_ms']:.0f} / {s['p95_ms']:.0f} | {f['p50_ms']:.0f} / {f['p95_ms']:.0f} |")
    print(f"fusion_cost extra_ms_p50={result['extra_ms_p50']:.0f} ratio_p50={result['ratio_p50']:.2f} "
          f"companion={result['companion_model']}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))
    return 0 if np.isfinite(result["ratio_p50"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
