"""Peak memory and time of one signature of a large photo, with the working size on and off.

Three photos: a 12 MP and a 24 MP JPEG of a synthetic bark-like texture (band-pass noise with
vertical fissures) and a 39.6 MP PNG of zeros (48 KB on the wire). For each photo, descriptor
(SIFT, DeepBark int8) and working size (the preset's `max_side`, and none), a fresh Python process
decodes the file and computes one signature at the preset settings, so that its peak RSS (VmHWM
of that process, which unlike `ru_maxrss` does not carry the parent's peak across exec) belongs
to that case alone; the peak after loading the backend is printed beside it.

    python benchmarks/working_resolution.py [--descriptors sift deepbark] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from indexer.core.imageio import decode_image, write_png  # noqa: E402
from indexer.core.keypoints import working_factor  # noqa: E402
from indexer.core.signatures import compute_signature, make_backend, preset  # noqa: E402

PHOTOS = {  # name: (width, height, format)
    "12 MP JPEG": (4000, 3000, "jpg"),
    "24 MP JPEG": (6000, 4000, "jpg"),
    "39.6 MP zero PNG": (6600, 6000, "png"),
}
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "amx_int8")


def cpu_summary() -> str:
    """The CPU model and which of the vector instruction sets OpenCV and onnxruntime use it has."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model in ("", platform.machine(), platform.processor()):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    have = [f for f in ISA_FLAGS if f in flags]
    return f"{model}; {os.cpu_count()} cores; ISA: {' '.join(have) or 'unknown'}"


def bark_texture(width: int, height: int, seed: int) -> np.ndarray:
    """(height, width, 3) u8: band-pass noise at four scales plus vertical fissures, a texture
    with corners at every scale for SIFT to find, like bark."""
    rng = np.random.default_rng(seed)
    grey = np.zeros((height, width), np.float32)
    for cell, weight in ((4, 0.25), (16, 0.5), (64, 1.0), (256, 0.8)):
        coarse = rng.standard_normal((height // cell + 2, width // cell + 2)).astype(np.float32)
        grey += weight * cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    fissures = rng.standard_normal(width // 24 + 2).astype(np.float32)
    grey += 1.5 * np.clip(cv2.resize(fissures[None, :], (width, 1), interpolation=cv2.INTER_CUBIC), 0, None)
    grey = (grey - grey.mean()) / (grey.std() + 1e-6)
    pixels = np.clip(110 + 40 * grey, 0, 255).astype(np.uint8)
    return cv2.merge([pixels, (pixels * 0.85).astype(np.uint8), (pixels * 0.7).astype(np.uint8)])


def write_photos(folder: Path) -> dict[str, Path]:
    paths = {}
    for seed, (name, (width, height, kind)) in enumerate(PHOTOS.items()):
        path = folder / f"photo-{width}x{height}.{kind}"
        if kind == "png":
            write_png(path, np.zeros((height, width, 3), np.uint8))
        else:
            ok, buffer = cv2.imencode(".jpg", bark_texture(width, height, seed), [cv2.IMWRITE_JPEG_QUALITY, 90])
            assert ok
            path.write_bytes(buffer.tobytes())
        paths[name] = path
    return paths


def peak_rss_mb() -> float:
    """This process's peak resident memory so far (VmHWM), in MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # no /proc: may include the parent's


def one_case(path: Path, descriptor: str, limited: bool) -> dict:
    """Runs in the child: decode `path` and compute one signature; its time and peak RSS."""
    backend = make_backend(descriptor)
    conf = preset(descriptor) if limited else replace(preset(descriptor), max_side=None)
    data = path.read_bytes()
    loaded_mb = peak_rss_mb()
    started, cpu_started = time.perf_counter(), time.process_time()
    image = decode_image(data, name=path.name)
    signature = compute_signature(image, None, backend, conf)
    seconds, cpu_seconds = time.perf_counter() - started, time.process_time() - cpu_started
    height, width = image.shape[:2]
    long_side = round(max(width, height) / working_factor(width, height, conf.phi, conf.max_side))
    return {"seconds": seconds, "cpu_seconds": cpu_seconds, "peak_rss_mb": peak_rss_mb(),
            "loaded_rss_mb": loaded_mb, "keypoints": len(signature), "working_long_side": long_side,
            "max_side": conf.max_side}


def run_case(path: Path, descriptor: str, limited: bool) -> dict:
    """One case in a fresh process, so that its peak RSS is its own."""
    command = [sys.executable, __file__, "--case", str(path), descriptor, "on" if limited else "off"]
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--descriptors", nargs="+", default=["sift", "deepbark"], choices=["sift", "deepbark"])
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    parser.add_argument("--case", nargs=3, metavar=("PHOTO", "DESCRIPTOR", "LIMIT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.case:
        path, descriptor, limit = args.case
        print(json.dumps(one_case(Path(path), descriptor, limit == "on")))
        return 0
    print(f"CPU: {cpu_summary()}")
    print(f"load average {os.getloadavg()[0]:.1f}; OpenCV {cv2.__version__}; DeepBark at int8; "
          "time s: wall, decode + signature; CPU s: of every thread of the process\n")
    header = (f"{'photo':<17} {'descriptor':<10} {'working size':>12} {'keypoints':>9} {'time s':>7} "
              f"{'peak RSS MB':>11} {'(loaded MB)':>11} {'CPU s':>6}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="barkid-working-") as scratch:
        photos = write_photos(Path(scratch))
        for name, path in photos.items():
            print(f"{name}: {path.stat().st_size / 1e3:,.0f} KB", flush=True)
        print("\n" + header)
        for name, path in photos.items():
            for descriptor in args.descriptors:
                pair = {}
                for limited in (True, False):
                    row = {"photo": name, "descriptor": descriptor, **run_case(path, descriptor, limited)}
                    rows.append(row)
                    pair[limited] = row
                    size = f"{row['working_long_side']} px" + ("" if limited else " (off)")
                    print(f"{name:<17} {descriptor:<10} {size:>12} {row['keypoints']:>9} {row['seconds']:>7.2f} "
                          f"{row['peak_rss_mb']:>11.0f} {row['loaded_rss_mb']:>11.0f} {row['cpu_seconds']:>6.2f}",
                          flush=True)
                on, off = pair[True], pair[False]
                print(f"{'':<17} {'':<10} {'off / on':>12} {'':>9} {off['seconds'] / on['seconds']:>6.1f}× "
                      f"{off['peak_rss_mb'] / on['peak_rss_mb']:>10.1f}×", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps({"benchmark": "working_resolution", "cpu": cpu_summary(),
                                         "results": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
