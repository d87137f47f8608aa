"""The peers table (docs/eval/peers.md) from the `barkid eval` reports of one or more forests: per
descriptor its GV mAP, P@1, the share of SIFT's remaining error it closes, keypoints and seconds a
photo; and one OS-PR figure per forest with every descriptor's GV curve.

    .venv/bin/python benchmarks/peers_report.py FOREST=REPORT.json[,REPORT.json...] ... [--figures DIR]
        [--time DATA --time-photos 6]

Each report holds SIFT's GV row (every peers run scores SIFT too, from the same cache); a fusion
row is its union GV, the service's score. Seconds a photo: the run's wall time on the
descriptor's signatures over the photos it computed them for (the queries, and the calibration
photos for a fusion's two descriptors), a fusion's the sum of its two descriptors' (each detects
SIFT's keypoints once: an upper bound); a shared machine inflates them, so compare them within one
run only. With `--time DATA`, each descriptor's signature of `--time-photos` test photos of DATA
is also computed afresh, on one thread: CPU seconds a photo, which a shared machine inflates far
less. Prints a markdown table, and the CPU and its ISA flags.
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
    """{descriptor: row} of one report's GV rows, with keypoints and seconds a photo."""
    entries = {e["descriptor"]: e for e in report["descriptors"]}
    fusion = report.get("fusion") or {}
    fused = set(fusion.get("descriptor", "").split("+")) if fusion else set()
    calibration = (fusion.get("calibration") or {}).get("photos", 0)
    timing = report.get("timing", {})
    rows = {}
    for row in report["main"]:
        if row["scoring"] not in ROW_SCORING or row.get("distractors", 0):
            continue
        name, summary = row["descriptor"], row["summary"]
        photos = summary["n_queries"] + (calibration if name in fused else 0)
        seconds = timing.get(f"signatures_{name}")
        entry = entries.get(name, {})
        rows[name] = {"map": summary["map"], "p_at_1": summary["p_at_1"], "queries": summary["n_queries"],
                      "keypoints": entry.get("keypoints_mean"),
                      "seconds": seconds / photos if seconds else None, "curve": row["curves"]["os_pr"]}
    for name in [n for n in rows if "+" in n]:  # a fusion: its descriptors' keypoints, both signatures' time
        members = [rows.get(m) for m in name.split("+")]
        if all(m is not None and m["seconds"] is not None for m in members):
            rows[name]["keypoints"] = members[0]["keypoints"]
            rows[name]["seconds"] = sum(m["seconds"] for m in members)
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
    lines = ["| forest | descriptor | GV mAP | GV P@1 | SIFT's error closed | keypoints / photo | s / photo (wall, "
             "in its run) | CPU s / photo |", "|---|---|---|---|---|---|---|---|"]
    for forest, rows in forests.items():
        sift = rows["sift"]["map"]
        for name in sorted(rows, key=lambda n: ORDER.index(n) if n in ORDER else len(ORDER)):
            r = rows[name]
            closed = "–" if name == "sift" else f"{(r['map'] - sift) / (1 - sift):+.0%}"
            keypoints = "–" if r["keypoints"] is None else f"{r['keypoints']:.0f}"
            seconds = "–" if r["seconds"] is None else f"{r['seconds']:.2f}"
            members = name.split("+")
            cpu_cell = f"{sum(cpu[m] for m in members):.2f}" if all(m in cpu for m in members) else "–"
            lines.append(f"| {forest} | {descriptor_label(name)} | {r['map']:.3f} | {r['p_at_1']:.3f} | {closed} | "
                         f"{keypoints} | {seconds} | {cpu_cell} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("forests", nargs="+", metavar="FOREST=REPORT[,REPORT...]")
    parser.add_argument("--figures", type=Path, default=None, help="write DIR/peers_<forest>_pr.png")
    parser.add_argument("--time", type=Path, default=None, metavar="DATA", help="also time the signatures on DATA")
    parser.add_argument("--time-photos", type=int, default=6)
    args = parser.parse_args(argv)
    forests: dict[str, dict[str, dict]] = {}
    for spec in args.forests:
        forest, _, paths = spec.partition("=")
        rows: dict[str, dict] = {}
        for path in paths.split(","):
            for name, row in rows_of(json.loads(Path(path).read_text())).items():
                rows.setdefault(name, row)  # SIFT's row: the first report's (every run's is the same)
        forests[forest] = rows
    names = sorted({n for rows in forests.values() for n in rows if "+" not in n}, key=ORDER.index)
    cpu = cpu_seconds(args.time, names, args.time_photos) if args.time is not None else None
    info = cpu_description()
    print(f"CPU: {info['model']}; {os.cpu_count()} CPUs; ISA: {' '.join(info['isa'])}; "
          f"load average {os.getloadavg()[0]:.1f}")
    print(table(forests, cpu))
    if args.figures is not None:
        for forest, rows in forests.items():
            curves = {f"{descriptor_label(n)} GV": tuple(rows[n]["curve"]) for n in ORDER if n in rows}
            path = plots.plot_os_pr(curves, args.figures / f"peers_{forest}_pr.png",
                                    title=f"OS-PR, {forest} forest, service scoring")
            print(f"figure: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
