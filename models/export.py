"""`barkid export CHECKPOINT OUT_DIR`: a trained DeepBark / SqueezeBark as ONNX, fp32 and int8.

Writes, all or nothing:
- OUT_DIR/<name>.onnx       fp32, dynamic batch: input "patches" (N, 1, 64, 64) float32 raw 0–255
                            grey, output "descriptors" (N, 128) l2-normalised; the graph does the
                            (x − 127.5)/128 scaling and the grey → 3 channel repeat itself;
- OUT_DIR/<name>.int8.onnx  static int8 QDQ quantisation (onnxruntime.quantization), calibrated on
                            real patches of DATA's Bark-Aligned files;
- OUT_DIR/<name>.json       sha256 and size of both, input / output spec, torch ↔ ONNX parity,
                            fp32 ↔ int8 agreement (descriptor cosine; validation P@1 of both
                            when DATA has a validation split; patch-retrieval mAP of both on
                            whole tuples of held-out test points when it has a test split),
                            training summary.

Parity (max |torch − onnxruntime| < 1e-4 on 256 real patches) is asserted: the export fails and
writes nothing when it does not hold. Neither ONNX file names the exporting machine: the
exporter's stack traces of its source files are stripped (`strip_machine_metadata`).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import re
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quant_pre_process,
    quantize_static,
)
from tqdm import tqdm

from models.data import BarkAlignedPoints, fixed_validation_pairs, split_surfaces
from models.files import write_durable
from models.networks import ARCHS, DESCRIPTOR_DIM, PATCH_SIZE, PatchDescriptor, build_network, parameter_count
from models.paths import recorded_path, resolve_recorded
from models.runtime import PATCHES_WHEN_UNRECORDED, OnnxDescriptor, sha256_of
from models.validation import batched_pair_p1, patch_retrieval_map

EXPORT_FORMAT = "barkid-descriptor/1"
OPSET = 18
PARITY_PATCHES = 256
PARITY_TOLERANCE = 1e-4
NAME_PATTERN = re.compile(r"^[a-z0-9][a-z0-9_-]*$")
# Node metadata of torch's exporter that quotes the exporting machine's source files (stack traces).
MACHINE_METADATA = frozenset({"pkg.torch.onnx.stack_trace"})


# ---------------------------------------------------------------------------------------------
# Patches for calibration and checks


def sample_patches(data: Path, count: int, seed: int = 0, split: str = "train") -> np.ndarray:
    """`count` distinct real patches (random photos of random points) from DATA's Bark-Aligned files.

    Uses the surfaces of `split` in DATA/splits.json when there is one, else every surface.
    → (count, 64, 64) uint8 (fewer when DATA holds fewer points).
    """
    data = Path(data)
    folder = data / "BarkAligned"
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} not found: calibration needs the output of `barkid align`")
    surfaces = split_surfaces(data, split) or sorted(p.stem for p in folder.glob("*.npy"))
    if not surfaces:
        raise ValueError(f"{folder} holds no <surface>.npy patch files")
    points = BarkAlignedPoints(data, surfaces)
    if len(points) == 0:
        raise ValueError(f"the {split} surfaces of {data} hold no points")
    # Draw (point, photo) cells without replacement, so a small data set still gives `count`.
    rng = np.random.default_rng([seed, 31337])
    ends = np.cumsum(points.patches_per_point)
    cells = rng.choice(int(ends[-1]), size=min(count, int(ends[-1])), replace=False)
    chosen = np.searchsorted(ends, cells, side="right")
    photos = (cells - (ends[chosen] - points.patches_per_point[chosen]))[:, None]
    return points.gather(chosen, photos)[:, 0]


def _split_points(data: Path, split: str) -> BarkAlignedPoints | None:
    """The points of the `split` surfaces listed in DATA/splits.json, or None without them."""
    surfaces = split_surfaces(data, split)
    return BarkAlignedPoints(Path(data), surfaces) if surfaces else None


def held_out_tuples(data: Path, limit: int = 200, seed: int = 0) -> np.ndarray | None:
    """Whole Bark-Aligned tuples of up to `limit` test-split points (never trained on).

    → (P, 12, 64, 64) u8 (points with fewer photos are left out so that every point has the same
    number of relevant patches), or None when DATA has no test split.
    """
    points = _split_points(data, "test")
    if points is None:
        return None
    full = np.flatnonzero(points.patches_per_point == points.patches_per_point.max())
    if len(full) < 2:
        return None
    rng = np.random.default_rng([seed, 104729])
    chosen = np.sort(rng.choice(full, size=min(limit, len(full)), replace=False))
    views = int(points.patches_per_point.max())
    return points.gather(chosen, np.tile(np.arange(views), (len(chosen), 1)))


def validation_pairs(data: Path, limit: int = 1000, seed: int = 0) -> np.ndarray | None:
    """Up to `limit` fixed validation pairs (V, 2, 64, 64) u8 of DATA, or None without a split."""
    points = _split_points(data, "validation")
    return fixed_validation_pairs(points, seed, limit) if points is not None and len(points) >= 2 else None


class PatchReader(CalibrationDataReader):
    """Feeds calibration patches (N, 64, 64) u8 to the quantiser in batches of (b, 1, 64, 64) f32."""

    def __init__(self, patches: np.ndarray, batch: int = 64) -> None:
        self.batches = [patches[s:s + batch, None].astype(np.float32) for s in range(0, len(patches), batch)]
        self.position = 0
        self.bar = tqdm(total=len(self.batches), desc="calibrate int8", unit="batch", file=sys.stderr)

    def get_next(self) -> dict | None:
        if self.position >= len(self.batches):
            self.bar.close()
            return None
        batch = self.batches[self.position]
        self.position += 1
        self.bar.update(1)
        return {"patches": batch}

    def rewind(self) -> None:
        self.position = 0


# ---------------------------------------------------------------------------------------------
# Export


def export_fp32(net: PatchDescriptor, path: Path, exporter: str = "dynamo") -> str:
    """ONNX fp32 with a dynamic batch dimension "N"; batch norm is folded into the convolutions.

    exporter "dynamo" (torch.export, the default of torch ≥ 2.9) or "legacy" (TorchScript);
    "dynamo" falls back to "legacy" if it fails. Returns the exporter that wrote the file.
    """
    if exporter not in ("dynamo", "legacy"):
        raise ValueError(f"unknown exporter {exporter!r}; expected 'dynamo' or 'legacy'")
    net = net.eval().cpu()
    dummy = torch.full((2, 1, PATCH_SIZE, PATCH_SIZE), 127.0)
    if exporter == "dynamo":
        # It warns about every torchvision operator it cannot register; this project has none.
        logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
        try:
            # Its progress lines would mix with ours; torch's own FutureWarnings are not ours to fix.
            with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
                warnings.simplefilter("ignore", FutureWarning)
                torch.onnx.export(net, (dummy,), str(path), input_names=["patches"],
                                  output_names=["descriptors"],
                                  dynamic_shapes={"patches": {0: torch.export.Dim("N", min=1)}},
                                  opset_version=OPSET, dynamo=True, external_data=False)
            return "dynamo"
        except Exception as error:  # any failure of the new exporter: use the proven one
            print(f"dynamo ONNX export failed ({type(error).__name__}: {error}); using the legacy exporter",
                  file=sys.stderr)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(net, (dummy,), str(path), input_names=["patches"], output_names=["descriptors"],
                          dynamic_axes={"patches": {0: "N"}, "descriptors": {0: "N"}},
                          opset_version=OPSET, do_constant_folding=True, dynamo=False)
    return "legacy"


def strip_machine_metadata(model: onnx.ModelProto) -> int:
    """Remove from every node of `model` (subgraphs included) what names the exporting machine:
    doc strings and the exporter's stack-trace metadata, which quote its source paths. Weights,
    attributes and graph structure are untouched, so the outputs stay bit-identical. Returns the
    number of entries removed."""
    removed = 0
    graphs = [model.graph]
    while graphs:
        graph = graphs.pop()
        for node in graph.node:
            if node.doc_string:
                node.doc_string = ""
                removed += 1
            kept = [entry for entry in node.metadata_props if entry.key not in MACHINE_METADATA]
            if len(kept) != len(node.metadata_props):
                removed += len(node.metadata_props) - len(kept)
                del node.metadata_props[:]
                node.metadata_props.extend(kept)
            for attribute in node.attribute:
                graphs.extend([attribute.g] if attribute.HasField("g") else [])
                graphs.extend(attribute.graphs)
    return removed


def strip_machine_metadata_file(path: Path) -> int:
    """`strip_machine_metadata` on the ONNX file `path`, rewritten in place when anything went."""
    model = onnx.load(str(path))
    removed = strip_machine_metadata(model)
    if removed:
        onnx.save(model, str(path))
    return removed


def quantize_int8(fp32_path: Path, int8_path: Path, calibration: np.ndarray, work: Path) -> dict:
    """Static int8 QDQ quantisation of the fp32 graph, calibrated (min/max) on real patches.

    Weights int8 (symmetric, per output channel), activations uint8 (asymmetric): U8S8 is the
    combination onnxruntime's x86 int8 kernels (VNNI / AMX) run fast — measured here on DeepBark,
    2 threads: U8S8 ≈ 3.8× the fp32 speed, S8S8 ≈ 0.2× — at the same accuracy. The input
    scaling, the channel repeat and the final l2 norm stay float. Returns the settings used.
    """
    prepared = work / "prepared.onnx"
    # ONNX's own shape inference suffices for this static conv graph; onnxruntime's symbolic one
    # cannot follow opset-18 ReduceL2 (axes as an input) and fails.
    quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
    settings = {"format": "QDQ", "weights": "int8 symmetric per channel", "activations": "uint8 asymmetric",
                "calibration_method": "MinMax", "calibration_patches": int(len(calibration)),
                "op_types": ["Conv", "Gemm", "MaxPool", "Relu", "Add", "Concat"]}
    quantize_static(str(prepared), str(int8_path), PatchReader(calibration),
                    quant_format=QuantFormat.QDQ, op_types_to_quantize=settings["op_types"],
                    per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax,
                    extra_options={"ActivationSymmetric": False, "WeightSymmetric": True})
    return settings


def export_network(net: PatchDescriptor, out_dir: Path, name: str | None = None,
                   calibration_data: Path | np.ndarray | None = None, calibration_patches: int = 512,
                   training: dict | None = None, threads: int = 2, seed: int = 0,
                   exporter: str = "dynamo") -> dict:
    """Export `net` to OUT_DIR/<name>.onnx, <name>.int8.onnx and <name>.json; returns the report.

    calibration_data: a Bark-Aligned folder (real patches for calibration and checks; its
    validation split, if any, also gives fp32 and int8 validation P@1) or an array of patches
    (N, 64, 64) u8 when there is no data folder (e.g. an untrained benchmark export).
    Nothing is written to OUT_DIR unless torch ↔ ONNX parity holds.
    """
    name = name or net.arch
    if not NAME_PATTERN.match(name):
        raise ValueError(f"model name {name!r} must be lower-case letters, digits, '-' or '_'")
    if calibration_data is None:
        raise ValueError("int8 calibration needs real patches: pass a Bark-Aligned DATA folder")
    if calibration_patches < 1:
        raise ValueError(f"calibration_patches must be at least 1, got {calibration_patches}")
    torch.set_num_threads(threads)
    out_dir = Path(out_dir)
    pairs = tuples = None
    if isinstance(calibration_data, np.ndarray):
        pool = np.asarray(calibration_data)
        if pool.dtype != np.uint8 or pool.ndim != 3 or pool.shape[1:] != (PATCH_SIZE, PATCH_SIZE):
            raise ValueError(f"calibration patches must be (N, 64, 64) uint8, got {pool.shape} {pool.dtype}")
        source = "patches passed in"
    else:
        pool = sample_patches(calibration_data, calibration_patches + PARITY_PATCHES, seed)
        pairs = validation_pairs(calibration_data, seed=seed)
        tuples = held_out_tuples(calibration_data, seed=seed)
        source = recorded_path(calibration_data)
    # Disjoint patches: the calibration ones, then the check ones (parity and int8 agreement).
    if len(pool) > PARITY_PATCHES:
        check, calibration = pool[:PARITY_PATCHES], pool[PARITY_PATCHES:PARITY_PATCHES + calibration_patches]
    else:
        check, calibration = pool, pool
    net = net.eval().cpu()
    started = time.perf_counter()
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        return _export_into(net, out_dir, name, check, calibration, pairs, tuples, source, training,
                            threads, exporter, started)
    except BaseException:
        if created and not any(out_dir.iterdir()):
            out_dir.rmdir()
        raise


def _export_into(net: PatchDescriptor, out_dir: Path, name: str, check: np.ndarray, calibration: np.ndarray,
                 pairs: np.ndarray | None, tuples: np.ndarray | None, source: str, training: dict | None,
                 threads: int, exporter: str, started: float) -> dict:
    """The body of `export_network`: the ONNX files are made in a scratch folder inside OUT_DIR and
    written into place (`write_durable`, the report last) only once every check has passed."""
    with tempfile.TemporaryDirectory(prefix=".export-", dir=out_dir) as tmp:
        work = Path(tmp)
        fp32_path, int8_path = work / f"{name}.onnx", work / f"{name}.int8.onnx"
        exporter = export_fp32(net, fp32_path, exporter)
        strip_machine_metadata_file(fp32_path)
        fp32_model = OnnxDescriptor(fp32_path, threads)
        with torch.no_grad():
            reference = net(torch.from_numpy(check[:, None].astype(np.float32))).numpy()
        onnx_fp32 = fp32_model.describe(check)
        parity = float(np.abs(onnx_fp32 - reference).max())
        if not parity < PARITY_TOLERANCE:
            raise RuntimeError(f"ONNX fp32 differs from torch by {parity:.3g} (limit {PARITY_TOLERANCE}) "
                               f"on {len(check)} patches; nothing written")
        quantisation = quantize_int8(fp32_path, int8_path, calibration, work)
        strip_machine_metadata_file(int8_path)
        int8_model = OnnxDescriptor(int8_path, threads)
        onnx_int8 = int8_model.describe(check)
        cosine = np.sum(onnx_fp32 * onnx_int8, axis=1) / np.maximum(
            np.linalg.norm(onnx_fp32, axis=1) * np.linalg.norm(onnx_int8, axis=1), 1e-12)
        agreement = {"patches": int(len(check)), "cosine_mean": float(cosine.mean()),
                     "cosine_min": float(cosine.min()), "cosine_p01": float(np.percentile(cosine, 1))}
        if pairs is not None:
            flat = pairs.reshape(-1, PATCH_SIZE, PATCH_SIZE)
            for precision, model in (("fp32", fp32_model), ("int8", int8_model)):
                desc = model.describe(flat).reshape(len(pairs), 2, -1)
                agreement[f"validation_p1_{precision}"] = batched_pair_p1(desc, batch_points=50)
            agreement["validation_pairs"] = int(len(pairs))
        if tuples is not None:
            flat = tuples.reshape(-1, PATCH_SIZE, PATCH_SIZE)
            for precision, model in (("fp32", fp32_model), ("int8", int8_model)):
                desc = model.describe(flat).reshape(*tuples.shape[:2], -1)
                agreement[f"test_patch_map_{precision}"] = patch_retrieval_map(desc)
            agreement["test_patch_map_drop"] = agreement["test_patch_map_fp32"] - agreement["test_patch_map_int8"]
            agreement["test_points"] = int(len(tuples))
            agreement["test_views"] = int(tuples.shape[1])
        files = {precision: {"file": path.name, "sha256": sha256_of(path), "bytes": path.stat().st_size}
                 for precision, path in (("fp32", fp32_path), ("int8", int8_path))}
        report = {
            "format": EXPORT_FORMAT, "name": name, "arch": net.arch, "files": files,
            "model_ids": {p: f"{name}-{p}:{f['sha256'][:12]}" for p, f in files.items()},
            "input": {"name": "patches", "shape": ["N", 1, PATCH_SIZE, PATCH_SIZE], "dtype": "float32",
                      "values": "raw grey 0-255; the graph scales (x - 127.5) / 128 and repeats to 3 channels"},
            "output": {"name": "descriptors", "shape": ["N", DESCRIPTOR_DIM], "dtype": "float32",
                       "l2_normalised": True},
            "opset": OPSET, "exporter": exporter, "parameters": parameter_count(net),
            "parity_fp32": {"patches": int(len(check)), "max_abs_diff": parity, "limit": PARITY_TOLERANCE},
            "int8": {**quantisation, "calibration_source": source, "agreement": agreement},
            "patches": dict((training or {}).get("patches", PATCHES_WHEN_UNRECORDED)),
            "training": training,
            "versions": {"torch": torch.__version__, "onnxruntime": ort.__version__},
            "export_seconds": round(time.perf_counter() - started, 2),
        }
        for path in (fp32_path, int8_path):
            write_durable(out_dir / path.name, path.read_bytes())
        write_durable(out_dir / f"{name}.json", json.dumps(report, indent=1).encode())
    return report


# ---------------------------------------------------------------------------------------------
# Checkpoints


def load_checkpoint(path: Path) -> tuple[PatchDescriptor, dict]:
    """A network and its checkpoint dict from OUT/best.pt or OUT/last.pt of `barkid train`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} not found")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # torch raises several types for a file that is not a checkpoint
        raise ValueError(f"{path} is not a readable torch checkpoint: {error}") from error
    if not isinstance(checkpoint, dict) or checkpoint.get("arch") not in ARCHS or "model" not in checkpoint:
        raise ValueError(f"{path} is not a `barkid train` checkpoint (no arch / model)")
    net = build_network(checkpoint["arch"])
    net.load_state_dict(checkpoint["model"])
    return net.eval(), checkpoint


def training_summary(checkpoint: dict, checkpoint_path: Path) -> dict:
    """What the model card needs about training: data, steps, wall time, validation P@1."""
    data = dict(checkpoint.get("data") or {})
    data.pop("train_surface_ids", None)
    data.pop("train_points_per_surface", None)
    data.pop("train_surface_folders", None)
    summary = {"checkpoint": recorded_path(checkpoint_path), "checkpoint_step": checkpoint.get("step"),
               "validation_p1": checkpoint.get("val_p1"), "conf": checkpoint.get("conf"), "data": data,
               "patches": data.get("patches") or PATCHES_WHEN_UNRECORDED}
    log_path = Path(checkpoint_path).parent / "log.json"
    if log_path.is_file():
        log = json.loads(log_path.read_text())
        summary.update({"steps_run": log.get("step"), "status": log.get("status"),
                        "train_seconds": log.get("train_seconds"), "best": log.get("best"),
                        "seconds_per_step": (log.get("history") or [{}])[-1].get("seconds_per_step")})
    return summary


@dataclass
class ExportConf:
    name: str | None = None              # file stem (default: the checkpoint's arch)
    calibration: Path | None = None      # Bark-Aligned DATA (default: the training data)
    calibration_patches: int = 512
    threads: int = 2
    exporter: str = "dynamo"


def main(conf: ExportConf, inputs: Path, out: Path) -> Path:
    """Export the checkpoint `inputs` into the folder `out`; returns OUT/<name>.json."""
    net, checkpoint = load_checkpoint(inputs)
    calibration = conf.calibration
    if calibration is None:
        recorded = (checkpoint.get("data") or {}).get("data")
        if recorded and resolve_recorded(recorded).is_dir():
            calibration = resolve_recorded(recorded)
        else:
            raise ValueError("int8 calibration needs real patches: pass --calibration DATA "
                             "(a Bark-Aligned folder)")
    name = conf.name or checkpoint["arch"]
    report = export_network(net, out, name=name, calibration_data=Path(calibration),
                            calibration_patches=conf.calibration_patches,
                            training=training_summary(checkpoint, inputs), threads=conf.threads,
                            exporter=conf.exporter)
    return Path(out) / f"{report['name']}.json"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="barkid export", description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", type=Path, help="best.pt or last.pt of `barkid train`")
    parser.add_argument("out_dir", type=Path, help="folder for <name>.onnx, <name>.int8.onnx, <name>.json")
    parser.add_argument("--name", default=None, help="file name stem (default: the checkpoint's arch)")
    parser.add_argument("--calibration", type=Path, default=None,
                        help="Bark-Aligned DATA folder for int8 calibration (default: the training data)")
    parser.add_argument("--calibration-patches", type=int, default=512)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--exporter", choices=("dynamo", "legacy"), default="dynamo",
                        help="torch ONNX exporter (dynamo falls back to legacy on failure)")
    return parser


def cli(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    conf = ExportConf(name=args.name, calibration=args.calibration, calibration_patches=args.calibration_patches,
                      threads=args.threads, exporter=args.exporter)
    try:
        path = main(conf, args.checkpoint, args.out_dir)
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        print(f"barkid export: error: {error}", file=sys.stderr)
        return 2
    report = json.loads(path.read_text())
    agreement = report["int8"]["agreement"]
    print(f"{report['name']}: parity {report['parity_fp32']['max_abs_diff']:.2e}, int8 cosine mean "
          f"{agreement['cosine_mean']:.4f} (min {agreement['cosine_min']:.4f}) -> {path.parent}")
    if "test_patch_map_fp32" in agreement:
        print(f"  held-out patch mAP ({agreement['test_points']} points x {agreement['test_views']} views): "
              f"fp32 {agreement['test_patch_map_fp32']:.4f}, int8 {agreement['test_patch_map_int8']:.4f} "
              f"(drop {agreement['test_patch_map_drop']:+.4f})")
    for precision, entry in report["files"].items():
        print(f"  {precision}: {entry['file']} {entry['bytes'] / 1e6:.1f} MB sha256 {entry['sha256'][:12]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
