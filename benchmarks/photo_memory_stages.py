"""Where a large photo's memory goes, stage by stage: the resident set of this process around each
stage of the service's own pipeline (decode, grey, resize, CLAHE, blur, bark map, SIFT detection,
SIFT description, patches, the companion network, the photo checks, the photo file), for a query
and an enrollment of each format of `photo_memory.py`.

    .venv/bin/python benchmarks/photo_memory_stages.py [--side 6292] [--kinds png-rgb8,jpeg]
                     [--enroll-max-side 1280]

tracemalloc does not see OpenCV's or ONNX Runtime's allocations, so each stage is measured by the
kernel's counters: the peak resident set VmHWM is reset (/proc/self/clear_refs) when a stage
starts and read when it ends. The functions of the pipeline are wrapped where they are looked up
(nothing of the pipeline is re-implemented here), so the figures are those of the code that
serves. Per stage: the resident set before it, its peak above that (what the stage adds at its
worst) and the resident set after it (MB). Stages nest: a stage's peak includes its inner ones.
`--enroll-max-side` measures another enrollment working size than the served 1,600 px (a change
of the signature: docs/decisions/working-pixels.md).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from identify import cpu_description  # noqa: E402
from photo_memory import TARGET_MB, photos  # noqa: E402

import indexer.core.imageio as imageio  # noqa: E402
import indexer.core.keypoints as keypoints  # noqa: E402
import indexer.core.signatures as signatures  # noqa: E402
import indexer.serving.photo_checks as photo_checks  # noqa: E402
from app.heap import give_back, limit_arenas  # noqa: E402
from app.uploads import decode_photo  # noqa: E402
from indexer import MAX_IMAGE_PIXELS  # noqa: E402
from indexer.serving.defaults import QUERY_MAX_SIDE  # noqa: E402
from indexer.serving.photo_files import store_photo  # noqa: E402


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def _mb(kb: int) -> float:
    return kb / 1024


@dataclass
class Stage:
    """One stage's figures (kB): the resident set before, the peak during, the resident set after."""

    name: str
    depth: int
    before: int
    peak: int
    after: int = 0


class Probe:
    """Nested stages, each with its own peak resident set (see the module notes)."""

    def __init__(self) -> None:
        self.open: list[Stage] = []
        self.stages: list[Stage] = []

    def _fold(self) -> None:
        """The peak since the last reset, into every open stage (a reset would lose it)."""
        hwm = _status_kb("VmHWM")
        for stage in self.open:
            stage.peak = max(stage.peak, hwm)

    @contextmanager
    def stage(self, name: str):
        self._fold()
        Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS
        rss = _status_kb("VmRSS")
        stage = Stage(name, len(self.open), rss, rss)
        self.open.append(stage)
        self.stages.append(stage)
        try:
            yield stage
        finally:
            self._fold()
            self.open.pop()
            stage.after = _status_kb("VmRSS")

    def wrap(self, owner, attribute: str, name: str) -> None:
        """Measure every call of `owner.attribute` as the stage `name`."""
        original = getattr(owner, attribute)

        def measured(*args, **kwargs):
            with self.stage(name):
                return original(*args, **kwargs)

        setattr(owner, attribute, measured)


class _MeasuredSift:
    """This thread's OpenCV SIFT with detect and compute measured as stages."""

    def __init__(self, probe: Probe, detector) -> None:
        self.probe, self.detector = probe, detector

    def detect(self, *args, **kwargs):
        with self.probe.stage("SIFT detect (pyramid + DoG)"):
            return self.detector.detect(*args, **kwargs)

    def compute(self, *args, **kwargs):
        with self.probe.stage("SIFT describe (pyramid)"):
            return self.detector.compute(*args, **kwargs)


def instrument(probe: Probe, companion) -> None:
    """Wrap the pipeline's stages where the pipeline looks them up."""
    probe.wrap(imageio, "_imdecode", "codec decode")
    probe.wrap(imageio, "_resize_reduced", "reduce the decode")
    probe.wrap(imageio, "grey_image", "colour -> grey (decode)")
    probe.wrap(signatures, "_grey", "colour -> grey (signature)")
    probe.wrap(keypoints, "prepare", "frame: resize, blur, bark map, CLAHE")
    probe.wrap(keypoints, "normalise_illumination", "CLAHE")
    probe.wrap(keypoints, "bark_distance", "bark-distance map")
    probe.wrap(signatures, "extract_patches", "patches (64 x 64)")
    probe.wrap(companion._descriptor, "describe", "companion network (ONNX)")
    probe.wrap(photo_checks, "measure_photo", "photo checks (sharpness, light)")
    sift = keypoints.sift
    measured = lambda threshold=keypoints.OPENCV_CONTRAST_THRESHOLD: _MeasuredSift(probe, sift(threshold))  # noqa: E731
    keypoints.sift = measured
    signatures.sift = measured


def run_photo(probe: Probe, kind: str, data: bytes, backend, companion, conf, work: Path) -> None:
    """A query (decode, signature at the query size, photo checks) and an enrollment (decode,
    signature at the enrollment size, photo file) of one photo, each its own top stage."""
    query = replace(conf, max_side=min(conf.max_side, QUERY_MAX_SIDE))
    for route, at in (("identify", query), ("createSurface", conf)):
        with probe.stage(f"{kind} {route}"):
            with probe.stage("decode"):
                image = decode_photo(data, kind, MAX_IMAGE_PIXELS, conf.max_side)  # as the routes do
            with probe.stage("signature"):
                signature, _ = signatures.compute_signature_pair(image, None, backend, companion, at)
            if route == "identify":
                photo_checks.measure_photo(image, signature.keypoints)
            else:
                with probe.stage("photo file"):
                    store_photo(work, f"{kind:0<64}"[:64], data)
            del image, signature
        give_back()


def report(probe: Probe, base_kb: int, sizes: dict[str, int]) -> None:
    print(f"process base (models loaded): {_mb(base_kb):.0f} MB")
    print("| stage | RSS before MB | peak above it MB | peak MB | RSS after MB | peak / 600 MB |")
    print("|---|---|---|---|---|---|")
    for s in probe.stages:
        name = ("&nbsp;&nbsp;" * s.depth) + s.name
        if s.depth == 0:
            kind = s.name.split()[0]
            name = f"**{s.name}** ({sizes[kind] / 2**20:.1f} MB body)"
        print(f"| {name} | {_mb(s.before):.0f} | {_mb(s.peak - s.before):.0f} | {_mb(s.peak):.0f} | "
              f"{_mb(s.after):.0f} | {_mb(s.peak) / TARGET_MB:.2f} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--side", type=int, default=6292)
    parser.add_argument("--kinds", default="", help="comma-separated photo kinds (default: every one)")
    parser.add_argument("--enroll-max-side", type=int, help="enrollment working size (default: the preset's)")
    args = parser.parse_args()
    limit_arenas()  # as `barkid serve`
    cpu = cpu_description()
    print(f"CPU: {cpu['model']}; ISA: {' '.join(cpu['isa'])}")
    conf = signatures.preset("sift", max_side=args.enroll_max_side)
    backend, companion = signatures.make_backend("sift"), signatures.make_backend("deepbark")
    made = photos(args.side)
    kinds = [k for k in args.kinds.split(",") if k] or list(made)
    probe = Probe()
    instrument(probe, companion)
    with tempfile.TemporaryDirectory() as work:
        run_photo(probe, "warm-up", made[kinds[0]][1], backend, companion, conf, Path(work))  # first calls
        probe.stages.clear()
        base = _status_kb("VmRSS")
        for kind in kinds:
            run_photo(probe, kind, made[kind][1], backend, companion, conf, Path(work))
    print(f"{args.side}×{args.side} = {args.side * args.side / 1e6:.1f} MP; signature conf: {conf}")
    report(probe, base, {k: len(made[k][1]) for k in kinds})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
