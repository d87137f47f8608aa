"""Peak memory and time of one signature of a large photo: reduced decode, full decode, no working size.

Four photos: a 12 MP and a 24 MP JPEG of a synthetic bark-like texture (band-pass noise with
vertical fissures), a 12 MP HEIC of the same texture and a 39.6 MP PNG of zeros. For each photo,
descriptor (SIFT, DeepBark int8) and mode, a fresh Python process decodes the file and computes
one signature at the preset settings, so that its peak RSS (VmHWM of that process, which unlike
`ru_maxrss` does not carry the parent's peak across exec) belongs to that case alone; the peak
after loading the backend is printed beside it. Modes:

- reduced: the service today, `decode_image(max_side=)` (a JPEG decoded at 1/2, 1/4 or 1/8 by
  libjpeg; PNG and HEIC decoded whole, then resized) and the preset's working size;
- full: the photo decoded at full size, then the preset's working size;
- off (with `--unlimited`): full decode and no working size (`max_side = None`), what a database
  whose stored signature settings record no working size runs. Slow: 20-60 s a case.

    python benchmarks/working_resolution.py [--descriptors sift deepbark] [--unlimited] [--json OUT.json]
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

from indexer.core.imageio import decode_image, photo_size, write_png  # noqa: E402
from indexer.core.keypoints import working_factor  # noqa: E402
from indexer.core.signatures import compute_signature, make_backend, preset  # noqa: E402

PHOTOS = {  # name: (width, height, format)
    "12 MP JPEG": (4000, 3000, "jpg"),
    "24 MP JPEG": (6000, 4000, "jpg"),
    "12 MP HEIC": (4000, 3000, "heic"),
    "39.6 MP zero PNG": (6600, 6000, "png"),
}
MODES = {"reduced": "reduced decode", "full": "full decode", "off": "no working size"}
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


def write_photos(folder: Path, names: list[str]) -> dict[str, Path]:
    paths = {}
    for seed, (name, (width, height, kind)) in enumerate(PHOTOS.items()):
        if name not in names:
            continue
        path = folder / f"photo-{width}x{height}.{kind}"
        if kind == "png":
            write_png(path, np.zeros((height, width, 3), np.uint8))
        elif kind == "heic":
            import pillow_heif

            pixels = np.ascontiguousarray(bark_texture(width, height, 0)[..., ::-1])  # the 12 MP JPEG's, as RGB
            pillow_heif.from_bytes(mode="RGB", size=(width, height), data=pixels.tobytes()).save(path, quality=90)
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


def one_case(path: Path, descriptor: str, mode: str) -> dict:
    """Runs in the child: decode `path` (reduced or not) and compute one signature; its time
    (decode and all), the decode's share and the peak RSS."""
    backend = make_backend(descriptor)
    conf = preset(descriptor) if mode != "off" else replace(preset(descriptor), max_side=None)
    data = path.read_bytes()
    loaded_mb = peak_rss_mb()
    started, cpu_started = time.perf_counter(), time.process_time()
    image = decode_image(data, name=path.name, max_side=conf.max_side if mode == "reduced" else None)
    decoded = time.perf_counter()
    signature = compute_signature(image, None, backend, conf)
    seconds, cpu_seconds = time.perf_counter() - started, time.process_time() - cpu_started
    width, height = photo_size(image)
    long_side = round(max(width, height) / working_factor(width, height, conf.phi, conf.max_side))
    return {"seconds": seconds, "decode_seconds": decoded - started, "cpu_seconds": cpu_seconds,
            "peak_rss_mb": peak_rss_mb(), "loaded_rss_mb": loaded_mb, "keypoints": len(signature),
            "working_long_side": long_side, "decoded_long_side": int(max(image.shape[:2])),
            "max_side": conf.max_side, "mode": mode}


def run_case(path: Path, descriptor: str, mode: str) -> dict:
    """One case in a fresh process, so that its peak RSS is its own."""
    command = [sys.executable, __file__, "--case", str(path), descriptor, mode]
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--descriptors", nargs="+", default=["sift", "deepbark"], choices=["sift", "deepbark"])
    parser.add_argument("--photos", nargs="+", default=list(PHOTOS), choices=list(PHOTOS), metavar="PHOTO",
                        help=f"which photos (default: all of {', '.join(PHOTOS)})")
    parser.add_argument("--unlimited", action="store_true", help="also run without a working size (slow)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    parser.add_argument("--case", nargs=3, metavar=("PHOTO", "DESCRIPTOR", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.case:
        path, descriptor, mode = args.case
        print(json.dumps(one_case(Path(path), descriptor, mode)))
        return 0
    modes = ["reduced", "full"] + (["off"] if args.unlimited else [])
    print(f"CPU: {cpu_summary()}")
    print(f"load average {os.getloadavg()[0]:.1f}; OpenCV {cv2.__version__}; DeepBark at int8; "
          "time s: wall, decode + signature (decode s: its decode share); CPU s: of every thread of the process\n")
    header = (f"{'photo':<17} {'descriptor':<10} {'mode':<16} {'decoded':>8} {'working':>8} {'keypoints':>9} "
              f"{'time s':>7} {'decode s':>8} {'peak RSS MB':>11} {'(loaded MB)':>11} {'CPU s':>6}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="barkid-working-") as scratch:
        photos = {name: path for name, path in write_photos(Path(scratch), args.photos).items()}
        for name, path in photos.items():
            print(f"{name}: {path.stat().st_size / 1e3:,.0f} KB", flush=True)
        print("\n" + header)
        for name, path in photos.items():
            for descriptor in args.descriptors:
                by_mode = {}
                for mode in modes:
                    row = {"photo": name, "descriptor": descriptor, **run_case(path, descriptor, mode)}
                    rows.append(row)
                    by_mode[mode] = row
                    print(f"{name:<17} {descriptor:<10} {MODES[mode]:<16} {row['decoded_long_side']:>8} "
                          f"{row['working_long_side']:>8} {row['keypoints']:>9} {row['seconds']:>7.2f} "
                          f"{row['decode_seconds']:>8.2f} {row['peak_rss_mb']:>11.0f} {row['loaded_rss_mb']:>11.0f} "
                          f"{row['cpu_seconds']:>6.2f}", flush=True)
                for other in modes[1:]:
                    slow, fast = by_mode[other], by_mode["reduced"]
                    print(f"{'':<17} {'':<10} {other + ' / reduced':<16} {'':>8} {'':>8} {'':>9} "
                          f"{slow['seconds'] / fast['seconds']:>6.1f}× {'':>8} "
                          f"{slow['peak_rss_mb'] / fast['peak_rss_mb']:>10.2f}×", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps({"benchmark": "working_resolution", "cpu": cpu_summary(),
                                         "results": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
