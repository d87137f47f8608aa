"""The peers table (docs/eval/peers.md) from the `barkid eval` reports of one or more forests: per
descriptor its GV mAP, P@1, the share of SIFT's remaining error it closes, keypoints and CPU
seconds a photo; and one OS-PR figure per forest with every descriptor's GV curve.

    .venv/bin/python benchmarks/peers_report.py FOREST=REPORT.json[,REPORT.json...] ... [--figures DIR]
        [--time DATA --time-photos 6 --cpu CPU.json]

Each report holds SIFT's GV row (every peers run scores SIFT too, from the same cache); a fusion
row is its union GV, the service's score. With `--time DATA`, each descriptor's signature of
`--time-photos` test photos of DATA is computed afresh on one thread: CPU seconds a photo (a
fusion's: the sum of its two descriptors', each detecting SIFT's keypoints once, an upper bound),
which a shared machine inflates far less than wall time (the runs' wall times depend on what
else ran, and on what the signature cache already held); every descriptor of the table is timed,
and with `--cpu FILE` the figures are written there, or read from it when it exists. Prints a
markdown table, and the CPU and its ISA flags.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from identify import cpu_description  # noqa: E402

from indexer.core.imageio import read_image, read_mask  # noqa: E402
from indexer.core.signatures import compute_signature, make_backend, preset  # noqa: E402
from indexer.pipeline.evaluation import plots  # noqa: E402
from indexer.pipeline.evaluation.datasets import load_dataset  # noqa: E402
from indexer.pipeline.evaluation.report import descriptor_label  # noqa: E402
from indexer.pipeline.evaluation.retrieval import limit_surfaces  # noqa: E402

ROW_SCORING = {"gv", "union_gv"}  # a descriptor's GV row; a fusion's union GV row (the service's score)
ORDER = ("sift", "rootsift", "deepbark", "sift+deepbark", "disk", "disk-sift", "aliked", "aliked-sift")


def rows_of(report: dict) -> dict[str, dict]:
    """{descriptor: row} of one report's GV rows, with keypoints a photo."""
    entries = {e["descriptor"]: e for e in report["descriptors"]}
    rows = {}
    for row in report["main"]:
        if row["scoring"] not in ROW_SCORING or row.get("distractors", 0):
            continue
        name, summary = row["descriptor"], row["summary"]
        rows[name] = {"map": summary["map"], "p_at_1": summary["p_at_1"], "queries": summary["n_queries"],
                      "keypoints": entries.get(name, {}).get("keypoints_mean"), "curve": row["curves"]["os_pr"]}
    for name in [n for n in rows if "+" in n]:  # a fusion: its descriptors' keypoints
        first = rows.get(name.split("+")[0])
        rows[name]["keypoints"] = first["keypoints"] if first else None
    return rows


def cpu_seconds(data: Path, names: list[str], photos: int) -> dict[str, float]:
    """{descriptor: CPU seconds of one signature}, the mean over `photos` test photos of data (the
    first of the 12 surfaces `barkid eval --max-surfaces 12` picks), computed afresh on one thread."""
    import torch

    torch.set_num_threads(1)
    dataset = load_dataset(data)
    items = dataset.photos_of(limit_surfaces(dataset, dataset.split("test"), 12, 0))[:photos]
    loaded = [(read_image(i.path), read_mask(i.mask_path) if i.mask_path else None) for i in items]
    out = {}
    for name in names:
        backend, conf = make_backend(name), preset(name)
        compute_signature(*loaded[0], backend, conf)  # the first call builds the network's kernels
        started = time.process_time()
        for image, mask in loaded:
            compute_signature(image, mask, backend, conf)
        out[name] = (time.process_time() - started) / len(loaded)
    return out


def table(forests: dict[str, dict[str, dict]], cpu: dict[str, float] | None = None) -> str:
    cpu = cpu or {}
    lines = ["| forest | descriptor | GV mAP | GV P@1 | SIFT's error closed | keypoints / photo | CPU s / photo |",
             "|---|---|---|---|---|---|---|"]
    for forest, rows in forests.items():
        sift = rows["sift"]["map"]
        for name in sorted(rows, key=lambda n: ORDER.index(n) if n in ORDER else len(ORDER)):
            r = rows[name]
            closed = "–" if name == "sift" else f"{(r['map'] - sift) / (1 - sift):+.0%}"
            keypoints = "–" if r["keypoints"] is None else f"{r['keypoints']:.0f}"
            members = name.split("+")
            cpu_cell = f"{sum(cpu[m] for m in members):.2f}" if all(m in cpu for m in members) else "–"
            lines.append(f"| {forest} | {descriptor_label(name)} | {r['map']:.3f} | {r['p_at_1']:.3f} | {closed} | "
                         f"{keypoints} | {cpu_cell} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("forests", nargs="+", metavar="FOREST=REPORT[,REPORT...]")
    parser.add_argument("--figures", type=Path, default=None, help="write DIR/peers_<forest>_pr.png")
    parser.add_argument("--time", type=Path, default=None, metavar="DATA", help="also time the signatures on DATA")
    parser.add_argument("--time-photos", type=int, default=6)
    parser.add_argument("--cpu", type=Path, default=None, help="CPU seconds a photo: written here, or read if there")
    args = parser.parse_args(argv)
    forests: dict[str, dict[str, dict]] = {}
    for spec in args.forests:
        forest, _, paths = spec.partition("=")
        rows: dict[str, dict] = {}
        for path in paths.split(","):
            for name, row in rows_of(json.loads(Path(path).read_text())).items():
                rows.setdefault(name, row)  # SIFT's row: the first report's (every run's is the same)
        forests[forest] = rows
    cpu = None
    if args.cpu is not None and args.cpu.is_file():
        cpu = json.loads(args.cpu.read_text())
    elif args.time is not None:
        cpu = cpu_seconds(args.time, [n for n in ORDER if "+" not in n], args.time_photos)
        if args.cpu is not None:
            args.cpu.write_text(json.dumps(cpu, indent=1))
    info = cpu_description()
    print(f"CPU: {info['model']}; {os.cpu_count()} CPUs; ISA: {' '.join(info['isa'])}; "
          f"load average {os.getloadavg()[0]:.1f}")
    print(table(forests, cpu))
    if args.figures is not None:
        for forest, rows in forests.items():
            curves = {f"{descriptor_label(n)} {'union GV' if '+' in n else 'GV'}": tuple(rows[n]["curve"])
                      for n in ORDER if n in rows}
            path = plots.plot_os_pr(curves, args.figures / f"peers_{forest}_pr.png",
                                    title=f"OS-PR, {forest} forest, service scoring")
            print(f"figure: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
