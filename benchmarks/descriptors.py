"""Patches per second of DeepBark and SqueezeBark, fp32 and int8, under onnxruntime on the CPU.

Measures `models.runtime.OnnxDescriptor.describe` on batches of 500 patches with 2 intra-op
threads (the service's setting on this machine). Uses the shipped models in models/weights/ when
both files of a model are there; otherwise exports an untrained network of the same architecture
into a temporary folder (same graph, same speed, meaningless descriptors) and says so.

    python benchmarks/descriptors.py [--threads 2] [--batch 500] [--seconds 5] [--json OUT.json]
                                     [--weights-dir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models.runtime import OnnxDescriptor, shipped_model_path  # noqa: E402

ARCHS = ("deepbark", "squeezebark")


def textures(count: int, seed: int = 0) -> np.ndarray:
    """Smooth random grey textures (count, 64, 64) uint8, a stand-in for patches."""
    rng = np.random.default_rng(seed)
    coarse = rng.random((count, 16, 16)).astype(np.float32)
    fine = np.repeat(np.repeat(coarse, 4, axis=1), 4, axis=2)
    noise = rng.normal(0, 0.05, fine.shape).astype(np.float32)
    return np.clip((fine + noise) * 255, 0, 255).astype(np.uint8)


def model_files(arch: str, scratch: Path, data: Path | None,
                weights_dir: Path | None = None) -> tuple[dict[str, Path], str]:
    """{precision: path} of the model in `weights_dir`, else of the shipped one when both files
    are there, else of an untrained export made in `scratch`."""
    if weights_dir is not None:
        given = {p: Path(weights_dir) / shipped_model_path(arch, p).name for p in ("fp32", "int8")}
        if all(path.is_file() for path in given.values()):
            return given, f"trained ({weights_dir})"
    shipped = {p: shipped_model_path(arch, p) for p in ("fp32", "int8")}
    if all(path.is_file() for path in shipped.values()):
        return shipped, "trained (models/weights)"
    import torch

    from models.export import export_network
    from models.networks import build_network

    torch.manual_seed(0)
    calibration = data if data is not None else textures(256, seed=1)
    export_network(build_network(arch), scratch, name=arch, calibration_data=calibration,
                   calibration_patches=256)
    return {"fp32": scratch / f"{arch}.onnx", "int8": scratch / f"{arch}.int8.onnx"}, \
        "UNTRAINED export (no shipped weights): speed only"


def patches_per_second(descriptor: OnnxDescriptor, patches: np.ndarray, seconds: float) -> dict:
    """Median and best throughput over repeated describe() calls of one batch, after a warm-up."""
    descriptor.describe(patches)
    times, cpu = [], []
    started = time.perf_counter()
    while time.perf_counter() - started < seconds or len(times) < 3:
        t0, c0 = time.perf_counter(), time.process_time()
        descriptor.describe(patches)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    median = float(np.median(times))
    # CPU seconds per batch do not grow when other jobs share the cores (wall time does).
    return {"patches_per_s": len(patches) / median, "best_patches_per_s": len(patches) / min(times),
            "ms_per_batch": 1000 * median, "cpu_s_per_batch": float(np.median(cpu)), "batches": len(times)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=500)
    parser.add_argument("--seconds", type=float, default=5.0, help="timed seconds per model and precision")
    parser.add_argument("--data", type=Path, default=None, help="Bark-Aligned folder for calibrating untrained exports")
    parser.add_argument("--archs", nargs="+", default=list(ARCHS), choices=ARCHS)
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    parser.add_argument("--weights-dir", type=Path, default=None,
                        help="a folder holding <arch>.onnx and <arch>.int8.onnx (an export not shipped in full)")
    args = parser.parse_args(argv)
    patches = textures(args.batch)
    results = []
    with tempfile.TemporaryDirectory(prefix="barkid-bench-") as scratch:
        for arch in args.archs:
            files, origin = model_files(arch, Path(scratch), args.data, args.weights_dir)
            for precision in ("fp32", "int8"):
                descriptor = OnnxDescriptor(files[precision], threads=args.threads)
                row = {"model": arch, "precision": precision, "model_id": descriptor.model_id,
                       "weights": origin, "size_mb": round(files[precision].stat().st_size / 1e6, 1),
                       **patches_per_second(descriptor, patches, args.seconds)}
                results.append(row)
                print(f"{arch:<12} {precision:<5} {row['patches_per_s']:8.0f} patches/s "
                      f"(best {row['best_patches_per_s']:.0f}; {row['ms_per_batch']:.0f} ms and "
                      f"{row['cpu_s_per_batch']:.2f} CPU-s per {args.batch}; {row['size_mb']} MB) [{origin}]",
                      flush=True)
    report = {"benchmark": "descriptors", "threads": args.threads, "batch": args.batch,
              "machine": platform.processor() or platform.machine(),
              "load_average_1min": os.getloadavg()[0], "results": results}
    print(f"load average {report['load_average_1min']:.1f} on {os.cpu_count()} cores")
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
