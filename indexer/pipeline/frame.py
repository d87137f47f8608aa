"""`barkid frame`: the marker frame as a print-ready sheet — PDF and SVG at exact scale and a PNG
at 300 dpi — with a ruler to check the printer's scale, the dictionary, ids, sizes and build
instructions, and `frame-<name>.json`, the definition `barkid align --frame` reads back.

One matplotlib drawing makes all three files, so they agree to the hairline: the figure is the
paper's size in inches and its one axes spans it in cm (y down), so a unit on the axes is a cm on
the paper. Markers are 6 × 6 images drawn without interpolation: exact cells, no seams between
neighbouring black cells (which separate rectangles show in PDF viewers).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from indexer.core.files import write_durable
from indexer.core.frame import FRAMES, MARKER_IDS, FrameSpec, load_frame, marker_bits

# Landscape paper sizes, cm (width, height).
PAPERS = {"a4": (29.7, 21.0), "letter": (27.94, 21.59), "a3": (42.0, 29.7), "a2": (59.4, 42.0),
          "a1": (84.1, 59.4)}
DEFAULT_PAPERS = {"page": ("a4", "letter"), "thesis": ("a1",)}
FORMATS = ("pdf", "svg", "png")
TOP_CM = 1.8  # title above the frame
RULER_GAP_CM = 0.8  # frame to ruler
MARGIN_CM = 0.8  # what a printer cannot reach


@dataclass(frozen=True)
class FrameConf:
    """frame: a name of `indexer.core.frame.FRAMES` or a frame-<name>.json; papers: paper names
    (default: A4 and Letter for the page frame, A1 for the thesis frame); dpi of the PNG."""

    frame: str = "page"
    papers: tuple[str, ...] = ()
    formats: tuple[str, ...] = FORMATS
    dpi: int = 300

    def __post_init__(self) -> None:
        unknown = [p for p in self.papers if p not in PAPERS]
        if unknown:
            raise ValueError(f"unknown paper {', '.join(unknown)}; expected some of {', '.join(PAPERS)}")
        bad = [f for f in self.formats if f not in FORMATS]
        if bad or not self.formats:
            raise ValueError(f"formats must be some of {', '.join(FORMATS)}, got {list(self.formats)}")
        if not (isinstance(self.dpi, int) and 50 <= self.dpi <= 1200):
            raise ValueError(f"dpi must be an integer in 50..1200, got {self.dpi!r}")


def placement(spec: FrameSpec, paper: str) -> tuple[float, float]:
    """Where the frame's top-left corner sits on the paper, cm from the paper's top-left.
    Raises ValueError when frame, ruler and title do not fit."""
    (pw, ph), (fw, fh) = PAPERS[paper], spec.size_cm
    needed = (fw + 2 * MARGIN_CM, TOP_CM + fh + RULER_GAP_CM + 1.2 + MARGIN_CM)
    if needed[0] > pw or needed[1] > ph:
        fits = [p for p, (w, h) in PAPERS.items() if w >= needed[0] and h >= needed[1]]
        raise ValueError(f"the {spec.name} frame ({fw:g} × {fh:g} cm) does not fit on {paper} "
                         f"({pw:g} × {ph:g} cm); papers it fits: {', '.join(fits) or 'none'}")
    return (pw - fw) / 2, TOP_CM


def _ruler(ax, x0: float, y0: float, length_cm: int) -> None:
    """A ruler of `length_cm` cm with mm ticks, its top-left at (x0, y0)."""
    ax.plot([x0, x0 + length_cm], [y0, y0], color="black", lw=0.6)
    for mm in range(10 * length_cm + 1):
        tick = 0.5 if mm % 10 == 0 else 0.35 if mm % 5 == 0 else 0.2
        ax.plot([x0 + mm / 10] * 2, [y0, y0 + tick], color="black", lw=0.4 if mm % 10 else 0.6)
        if mm % 10 == 0:
            ax.text(x0 + mm / 10, y0 + 0.85, str(mm // 10), ha="center", va="center", fontsize=6)
    ax.text(x0 + length_cm + 0.3, y0 + 0.3, f"← must measure {length_cm}.0 cm; if not, print again at 100 % "
            "(\"actual size\", no fit to page)", ha="left", va="center", fontsize=7)


def instructions(spec: FrameSpec) -> list[str]:
    """The build instructions, printed in the window (cut away later) and written beside."""
    (w, h), (fw, fh) = spec.window_cm, spec.size_cm
    return [
        "1. Print at 100 % (actual size). Check the ruler under the frame: it must measure exactly as marked.",
        "2. Glue the sheet flat on stiff card or board. Do not bend the markers.",
        f"3. Cut along the solid outline ({fw:g} × {fh:g} cm) and cut out the window "
        f"({w:g} × {h:g} cm, dashed, where this text is).",
        "4. Hold or pin the frame flat against the bark; the bark shows through the window.",
        "5. Photograph the whole frame: all four markers sharp and in view, no glare on them,",
        "   the frame filling most of the photo. Several photos per tree, from slightly different angles.",
        f"Markers: {spec.dictionary}, ids 0 1 2 3 clockwise from the top-left, {spec.marker_cm:g} cm "
        f"squares on {spec.quiet_cm:g} cm of white.",
        f"Align with: barkid align PHOTOS OUT --frame frame-{spec.name}.json",
    ]


def draw_sheet(spec: FrameSpec, paper: str, dpi: int | None = None):
    """The sheet as a matplotlib Figure of the paper's size, axes in cm (y down). With dpi (a
    raster), the axes are stretched by the fraction of a pixel the raster's whole-pixel size cuts
    off, so that a cm is exactly dpi / 2.54 pixels from the top-left corner."""
    from matplotlib.figure import Figure

    (pw, ph), (fw, fh) = PAPERS[paper], spec.size_cm
    x0, y0 = placement(spec, paper)
    fig = Figure(figsize=(pw / 2.54, ph / 2.54))
    fx, fy = (1.0, 1.0) if dpi is None else (pw / 2.54 * dpi / int(pw / 2.54 * dpi), ph / 2.54 * dpi / int(ph / 2.54 * dpi))
    ax = fig.add_axes((0, 1 - fy, fx, fy))
    ax.set_xlim(0, pw)
    ax.set_ylim(ph, 0)
    ax.set_axis_off()
    ax.text(x0, TOP_CM - 0.8, f"barkid frame \"{spec.name}\" — {fw:g} × {fh:g} cm, window "
            f"{spec.window_cm[0]:g} × {spec.window_cm[1]:g} cm — {spec.dictionary} ids 0–3 — {paper}",
            ha="left", va="center", fontsize=10, weight="bold")
    ax.plot([x0, x0 + fw, x0 + fw, x0, x0], [y0, y0, y0 + fh, y0 + fh, y0], color="0.3", lw=0.5)
    window = spec.window_corners_cm() + (x0, y0)
    ax.plot(*np.vstack([window, window[:1]]).T, color="0.3", lw=0.5, ls=(0, (4, 3)))
    half = spec.marker_cm / 2
    for marker_id, (cx, cy) in zip(MARKER_IDS, spec.marker_centres_cm() + (x0, y0)):
        ax.imshow(marker_bits(marker_id, spec.dictionary), cmap="gray_r", vmin=0, vmax=1, interpolation="none",
                  extent=(cx - half, cx + half, cy + half, cy - half), zorder=3)
        below = cy + (spec.quiet_cm / 2 + (spec.border_cm - spec.quiet_cm) / 4)
        ax.text(cx, min(below, cy + spec.border_cm / 2 - 0.1), f"id {marker_id}", ha="center", va="center",
                fontsize=6, color="0.35")
    ax.set_xlim(0, pw)  # imshow resets the limits
    ax.set_ylim(ph, 0)
    (wx0, wy0), (wx1, wy1) = window[0], window[2]
    lines = instructions(spec)
    size = min(8.0, (wy1 - wy0) / len(lines) / 0.0353 / 1.5, (wx1 - wx0) / 0.0353 / 0.55 / max(map(len, lines)))
    for i, line in enumerate(lines):
        ax.text(wx0 + 0.4, wy0 + 0.4 + (i + 0.5) * (wy1 - wy0 - 0.8) / len(lines), line, ha="left",
                va="center", fontsize=size, color="0.25")
    _ruler(ax, x0, y0 + fh + RULER_GAP_CM, 10 if fw < 40 else 20)
    return fig


def _figure_bytes(fig, fmt: str, dpi: int) -> bytes:
    buffer = io.BytesIO()
    metadata = {"pdf": {"CreationDate": None, "ModDate": None}, "svg": {"Date": None}}.get(fmt, {})
    fig.savefig(buffer, format=fmt, dpi=dpi, metadata=metadata or None)
    return buffer.getvalue()


def build_notes(spec: FrameSpec) -> str:
    """frame-<name>.md: the instructions and the exact geometry."""
    rows = "\n".join(f"| {i} | {['top-left', 'top-right', 'bottom-right', 'bottom-left'][i]} | "
                     f"{x:g} | {y:g} |" for i, (x, y) in zip(MARKER_IDS, spec.marker_centres_cm()))
    merged: list[str] = []
    for line in instructions(spec):  # a line starting with spaces continues the one before
        if line.startswith(" ") and merged:
            merged[-1] += " " + line.strip()
        else:
            merged.append(line)
    steps = "\n".join(line if line[0].isdigit() else f"\n{line}" for line in merged)
    return (f"# Marker frame \"{spec.name}\"\n\n{steps}\n\n"
            f"Outer size {spec.size_cm[0]:g} × {spec.size_cm[1]:g} cm; bark window {spec.window_cm[0]:g} × "
            f"{spec.window_cm[1]:g} cm, {spec.border_cm:g} cm of border around it. Markers: {spec.dictionary}, "
            f"black squares of {spec.marker_cm:g} cm ({spec.marker_cm / 6:g} cm cells) on white squares of "
            f"{spec.quiet_cm:g} cm, upright. Marker centres, cm from the frame's top-left corner:\n\n"
            f"| id | corner | x | y |\n|---|---|---|---|\n{rows}\n\n"
            "A frame built of wood to these sizes, with the markers printed at exact size and glued on, "
            f"aligns with the same frame-{spec.name}.json.\n")


def main(conf: FrameConf, inputs: None, out: Path) -> Path:
    """Write frame-<name>.json, frame-<name>.md and frame-<name>-<paper>.<pdf|svg|png> under
    `out`. Returns `out`."""
    spec = load_frame(conf.frame)
    papers = conf.papers or DEFAULT_PAPERS.get(spec.name, ("a4",))
    layouts = {paper: placement(spec, paper) for paper in papers}  # refuses before writing anything
    out = Path(out)
    sheets = {}
    for paper, (x0, y0) in layouts.items():
        for fmt in conf.formats:
            fig = draw_sheet(spec, paper, conf.dpi if fmt == "png" else None)
            write_durable(out / f"frame-{spec.name}-{paper}.{fmt}", _figure_bytes(fig, fmt, conf.dpi))
        sheets[paper] = {"paper_cm": list(PAPERS[paper]), "frame_top_left_cm": [x0, y0],
                         "files": [f"frame-{spec.name}-{paper}.{fmt}" for fmt in conf.formats],
                         "png_dpi": conf.dpi}
    record = {"frame": spec.to_json(), "sheets": sheets}
    write_durable(out / f"frame-{spec.name}.json", (json.dumps(record, indent=1) + "\n").encode())
    write_durable(out / f"frame-{spec.name}.md", build_notes(spec).encode())
    return out


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="barkid frame",
        description="Write a print-ready marker frame (PDF, SVG, 300 dpi PNG) and its definition for barkid align.")
    parser.add_argument("out", metavar="OUT", type=Path, help="output folder")
    parser.add_argument("--frame", default="page", help=f"one of {', '.join(FRAMES)} (default page: one "
                        "A4 / Letter page) or a frame-<name>.json")
    parser.add_argument("--paper", default="", help=f"comma-separated, of {', '.join(PAPERS)} (default: a4,letter "
                        "for the page frame, a1 for the thesis frame)")
    parser.add_argument("--formats", default=",".join(FORMATS), help="comma-separated, of pdf,svg,png (default all)")
    parser.add_argument("--dpi", type=int, default=300, help="resolution of the PNG (default 300)")
    args = parser.parse_args(argv)
    try:
        conf = FrameConf(frame=args.frame, papers=tuple(p for p in args.paper.split(",") if p),
                         formats=tuple(f for f in args.formats.split(",") if f), dpi=args.dpi)
        out = main(conf, None, args.out)
    except ValueError as error:
        print(f"barkid frame: {error}", file=sys.stderr)
        return 2
    record = json.loads((out / f"frame-{load_frame(conf.frame).name}.json").read_text())
    for paper, sheet in record["sheets"].items():
        print(f"{paper}: {', '.join(sheet['files'])}")
    return 0
