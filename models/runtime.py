"""Serving-time patch descriptors: the exported DeepBark / SqueezeBark ONNX graphs under onnxruntime.

Needs numpy and onnxruntime only — never torch — so the service stays small (checked by
import-linter and by tests/models/test_runtime.py).

File names: `<name>.onnx` is fp32, `<name>.int8.onnx` the int8 quantisation (`barkid export`).
The graph takes "patches" (N, 1, 64, 64) float32 raw 0–255 grey and returns "descriptors"
(N, 128) l2-normalised; scaling and channel repeat happen inside the graph.

How the patches must be cut is a property of the model (it was trained on such patches): the
export report `<name>.json` beside the file says so under "patches" ({"mode", "orientation",
"detect_sigma", "detect_contrast", "detect_normalise"}). A report without "patches", or without some
of its keys, stands for `PATCHES_WHEN_UNRECORDED`: structure-oriented patches of SIFT keypoints
found without blur or illumination normalisation at OpenCV's default contrast threshold 0.04.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import onnxruntime as ort

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
PRECISIONS = ("int8", "fp32")
PATCH_SIZE = 64
INPUT_NAME = "patches"
OUTPUT_NAME = "descriptors"
# Intra-op threads of an InferenceSession when neither the caller nor BARKID_ONNX_THREADS names them: one,
# so that a query's network leaves the other core to SIFT's search (docs/decisions/companion-cost.md).
DEFAULT_THREADS = 1
# The patches of a model whose export report does not record them (no "patches", or some keys missing).
PATCHES_WHEN_UNRECORDED = {"mode": "oriented", "orientation": "structure", "detect_sigma": 0.0, "detect_contrast": 0.04,
                           "detect_normalise": "none"}


def model_file_name(name: str, precision: str = "int8") -> str:
    """`deepbark`, `int8` → `deepbark.int8.onnx`; `fp32` → `deepbark.onnx`."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; expected one of {PRECISIONS}")
    if not name or "/" in name or "\\" in name or name.startswith("."):
        raise ValueError(f"bad model name {name!r}")
    return f"{name}.int8.onnx" if precision == "int8" else f"{name}.onnx"


def shipped_model_path(name: str = "deepbark", precision: str = "int8", must_exist: bool = False) -> Path:
    """Path of a shipped model in models/weights/. With must_exist, a missing file raises
    FileNotFoundError saying how to produce it (callers that report availability themselves,
    like `indexer.core.signatures.make_backend`, check the path instead)."""
    path = WEIGHTS_DIR / model_file_name(name, precision)
    if must_exist and not path.is_file():
        raise FileNotFoundError(_missing_message(path))
    return path


def _missing_message(path: Path) -> str:
    return (f"ONNX descriptor model {path} not found. Train and export it: `barkid train DATA RUN "
            f"--arch deepbark`, then `barkid export RUN/best.pt {path.parent} --name deepbark`.")


def sha256_of(path: Path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks (model ids, export reports)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class OnnxDescriptor:
    """128-d descriptors of 64×64 grey patches from an exported ONNX model.

    threads: onnxruntime intra-op threads (None: ``BARKID_ONNX_THREADS`` when set, else
    `DEFAULT_THREADS`). One thread also stops its spin-waiting, which only burns a core that the
    query's own SIFT search, or other processes of the machine, need: on the shared 2-core
    machine one thread described 500 patches in half the time two did
    (docs/decisions/companion-cost.md).
    chunk: patches per inference call, bounding memory for large inputs.
    model_id: "<name>-<precision>:<sha256[:12]>" of the file, stored with every signature.
    patches: how its input patches are cut, from the export report beside the file
    (`patch_settings`).
    """

    def __init__(self, path: str | Path, threads: int | None = None, chunk: int = 512) -> None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(_missing_message(path))
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be at least 1, got {threads}")
        if chunk < 1:
            raise ValueError(f"chunk must be at least 1, got {chunk}")
        self.path = path
        self.precision = "int8" if path.name.endswith(".int8.onnx") else "fp32"
        self.name = path.name.removesuffix(".onnx").removesuffix(".int8")
        self.sha256 = sha256_of(path)
        self.model_id = f"{self.name}-{self.precision}:{self.sha256[:12]}"
        self.chunk = chunk
        self.patches = patch_settings(path)
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.inter_op_num_threads = 1
        # No memory arena: a 512-patch batch's activations (~95 MB) are freed after each call
        # instead of kept for the process's life (docs/decisions/working-pixels.md); same output.
        options.enable_cpu_mem_arena = False
        if threads is None and os.environ.get("BARKID_ONNX_THREADS", "").strip():
            threads = int(os.environ["BARKID_ONNX_THREADS"])
            if threads < 1:
                raise ValueError(f"BARKID_ONNX_THREADS must be at least 1, got {threads}")
        self.threads = DEFAULT_THREADS if threads is None else int(threads)
        options.intra_op_num_threads = self.threads
        if self.threads == 1:
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own exception types for a bad file
            raise ValueError(f"{path} is not a loadable ONNX model: {error}") from error
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if [i.name for i in inputs] != [INPUT_NAME] or OUTPUT_NAME not in [o.name for o in outputs]:
            raise ValueError(f"{path} is not a barkid descriptor model: inputs {[i.name for i in inputs]}, "
                             f"outputs {[o.name for o in outputs]} (expected {INPUT_NAME!r} → {OUTPUT_NAME!r})")
        dim = next(o for o in outputs if o.name == OUTPUT_NAME).shape[-1]
        self.dim = int(dim) if isinstance(dim, int) else 128

    def describe(self, patches: np.ndarray) -> np.ndarray:
        """patches (N, 64, 64) uint8 grey → descriptors (N, dim) float32, l2-normalised rows."""
        patches = np.asarray(patches)
        if patches.dtype != np.uint8 or patches.ndim != 3 or patches.shape[1:] != (PATCH_SIZE, PATCH_SIZE):
            raise ValueError(f"describe wants uint8 patches (N, {PATCH_SIZE}, {PATCH_SIZE}), "
                             f"got {patches.dtype} {patches.shape}")
        out = np.empty((len(patches), self.dim), np.float32)
        for start in range(0, len(patches), self.chunk):
            batch = patches[start:start + self.chunk, None].astype(np.float32)
            out[start:start + len(batch)] = self.session.run([OUTPUT_NAME], {INPUT_NAME: batch})[0]
        return out

    def __repr__(self) -> str:
        return f"OnnxDescriptor({self.model_id}, {self.path})"


def patch_settings(model_path: str | Path) -> dict:
    """{"mode", "orientation", "detect_sigma", "detect_contrast", "detect_normalise"} of the patches a model
    file was trained on, read
    from the export report `<name>.json` beside it; `PATCHES_WHEN_UNRECORDED` for the keys the
    report lacks, or all of them without a report."""
    path = Path(model_path)
    stem = path.name.removesuffix(".onnx").removesuffix(".int8")
    report = path.with_name(f"{stem}.json")
    recorded = None
    if report.is_file():
        try:
            recorded = json.loads(report.read_text()).get("patches")
        except (ValueError, AttributeError) as error:
            raise ValueError(f"{report} is not a readable export report: {error}") from error
    return {**PATCHES_WHEN_UNRECORDED, **(recorded or {})}
