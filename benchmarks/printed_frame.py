"""Rendered phone photos of the printed page frame: how exactly `barkid align` registers them,
and where the contact sheet's blur threshold falls.

    .venv/bin/python benchmarks/printed_frame.py [--photos 8] [--dpi 300] [--size 2000x1500]
        [--blur 0 1 1.5 2 3 4 6] [--out results.json]

`barkid frame` draws the page frame on A4 at --dpi; `indexer.synth.printed` photographs it
(window cut out, bark behind) with the renderer's camera, one hand-held pose per seed 0..N-1.
Per photo: whether it aligned, the largest distance (photo pixels) between the bark window's
corners through the found homography and through the true one, the reprojection error of the
16 marker corners (pixels and mm on the frame) and whether the contact sheet flags a problem. Then every photo blurred by each
--blur σ (photo pixels, Gaussian): the share still aligned, the median sharpness and the share
flagged "blur". Prints the figures, the CPU and its ISA flags.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from identify import cpu_description  # noqa: E402

from indexer.core.frame import PAGE_FRAME  # noqa: E402
from indexer.core.imageio import read_image, write_jpeg  # noqa: E402
from indexer.pipeline.align import main as align  # noqa: E402
from indexer.pipeline.align_conf import AlignConf  # noqa: E402
from indexer.pipeline.frame import FrameConf  # noqa: E402
from indexer.pipeline.frame import main as frame  # noqa: E402
from indexer.pipeline.markers import ReferenceFrame  # noqa: E402
from indexer.synth.printed import photograph_sheet  # noqa: E402


def _aligned(photos: dict[str, np.ndarray], frame_file: Path, work: Path, name: str) -> dict[str, dict]:
    folder = work / name / "PG-tree-1_frame-1"
    folder.mkdir(parents=True)
    for stem, image in photos.items():
        write_jpeg(folder / f"{stem}.jpg", image, 92)
    out = align(AlignConf(frame=str(frame_file), progress=False), work / name, work / f"{name}-out")
    entries = json.loads((out / "alignment.json").read_text())["photos"]
    return {Path(e["file"]).stem: e for e in entries}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=int, default=8)
    parser.add_argument("--dpi", type=int, default=300)
    parser.add_argument("--size", default="2000x1500")
    parser.add_argument("--blur", type=float, nargs="+", default=[0, 1, 1.5, 2, 3, 4, 6])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    work = Path(tempfile.mkdtemp(prefix="printed-frame-"))
    sheet_dir = frame(FrameConf(papers=("a4",), formats=("png",), dpi=args.dpi), None, work / "frame")
    record = json.loads((sheet_dir / "frame-page.json").read_text())
    offset, k = np.array(record["sheets"]["a4"]["frame_top_left_cm"]), args.dpi / 2.54
    sheet = read_image(sheet_dir / "frame-page-a4.png")
    window = (PAGE_FRAME.window_corners_cm() + offset) * k - 0.5
    photos, truth = {}, {}
    for seed in range(args.photos):
        photos[f"p{seed:02d}"], truth[f"p{seed:02d}"] = photograph_sheet(sheet, k, window, size=size, seed=seed)
    entries = _aligned(photos, sheet_dir / "frame-page.json", work, "sharp")
    rframe = ReferenceFrame.from_spec(PAGE_FRAME, 36.0)
    kr, (ox, oy) = rframe.px_per_cm, offset
    r_to_sheet = np.array([[k / kr, 0, (0.5 / kr + ox) * k - 0.5], [0, k / kr, (0.5 / kr + oy) * k - 0.5], [0, 0, 1]])
    corners = rframe.bark_window.reshape(-1, 1, 2)
    window_px, reprojection, reprojection_mm, flagged = [], [], [], []
    for stem, entry in entries.items():
        if entry["status"] == "ok":
            true = cv2.perspectiveTransform(corners, truth[stem] @ r_to_sheet)
            found = cv2.perspectiveTransform(corners, np.array(entry["H_R_to_photo"]))
            window_px.append(float(np.linalg.norm(true - found, axis=-1).max()))
            reprojection.append(float(entry["checks"]["reprojection_px"]))
            reprojection_mm.append(float(entry["checks"]["reprojection_mm"]))
        flagged.append(bool(entry["checks"]["problems"]))
    sweep = []
    for sigma in args.blur:
        blurred = {s: (cv2.GaussianBlur(p, (0, 0), sigma) if sigma > 0 else p) for s, p in photos.items()}
        got = _aligned(blurred, sheet_dir / "frame-page.json", work, f"blur-{sigma:g}")
        sharp = [e["checks"]["sharpness"] for e in got.values() if e["checks"]["sharpness"] is not None]
        sweep.append({"sigma": sigma, "aligned": float(np.mean([e["status"] == "ok" for e in got.values()])),
                      "sharpness_median": float(np.median(sharp)) if sharp else None,
                      "flagged_blur": float(np.mean([any(p["kind"] == "blur" for p in e["checks"]["problems"])
                                                     for e in got.values()]))})
    result = {"photos": args.photos, "dpi": args.dpi, "size": list(size), "aligned": len(window_px),
              "window_corner_px": {"median": float(np.median(window_px)), "max": float(np.max(window_px))},
              "reprojection_px": {"median": float(np.median(reprojection)), "max": float(np.max(reprojection))},
              "reprojection_mm": {"median": float(np.median(reprojection_mm)), "max": float(np.max(reprojection_mm))},
              "flagged": float(np.mean(flagged)),
              "blur_sweep": sweep, "cpu": cpu_description(), "cpus": os.cpu_count()}
    print(f"aligned {len(window_px)}/{args.photos} photos ({size[0]}x{size[1]}, sheet at {args.dpi} dpi); "
          f"bark window corners off the truth by median {result['window_corner_px']['median']:.2f}, "
          f"max {result['window_corner_px']['max']:.2f} px; reprojection median "
          f"{result['reprojection_px']['median']:.2f}, max {result['reprojection_px']['max']:.2f} px "
          f"(median {result['reprojection_mm']['median']:.2f}, max {result['reprojection_mm']['max']:.2f} mm); "
          f"any problem flagged on {result['flagged']:.0%}")
    for row in sweep:
        print(f"  blur σ={row['sigma']:g}: aligned {row['aligned']:.0%}, sharpness median "
              f"{row['sharpness_median']:.3f}, flagged blur {row['flagged_blur']:.0%}")
    print(f"CPU: {result['cpu']['model']}; {result['cpus']} CPUs; ISA: {' '.join(result['cpu']['isa'])}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
