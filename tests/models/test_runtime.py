"""`models.runtime`: onnxruntime only (no torch), chunked describe, model ids, clear errors."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from models.export import sample_patches
from models.runtime import PATCHES_WHEN_UNRECORDED, WEIGHTS_DIR, OnnxDescriptor, patch_settings, shipped_model_path

REPO = Path(__file__).resolve().parents[2]


def test_runtime_describes_patches_without_importing_torch(squeezebark_export, bark_aligned, tmp_path):
    out, _ = squeezebark_export
    np.save(tmp_path / "patches.npy", sample_patches(bark_aligned, 10, seed=3))
    script = f"""
import json, sys
import numpy as np
from models.runtime import OnnxDescriptor
descriptor = OnnxDescriptor({str(out / 'squeezebark.int8.onnx')!r}, threads=1)
d = descriptor.describe(np.load({str(tmp_path / 'patches.npy')!r}))
print(json.dumps({{"shape": list(d.shape), "dtype": str(d.dtype),
                  "norms": np.linalg.norm(d, axis=1).tolist(), "model_id": descriptor.model_id,
                  "torch": sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))}}))
"""
    result = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["torch"] == []
    assert report["shape"] == [10, 128] and report["dtype"] == "float32"
    assert np.allclose(report["norms"], 1.0, atol=1e-4)
    assert report["model_id"].startswith("squeezebark-int8:")


def test_describe_in_chunks_equals_one_call_and_ids_name_the_file(squeezebark_export, bark_aligned):
    out, report = squeezebark_export
    patches = sample_patches(bark_aligned, 20, seed=4)
    whole = OnnxDescriptor(out / "squeezebark.onnx", threads=1)
    chunked = OnnxDescriptor(out / "squeezebark.onnx", threads=1, chunk=6)
    assert np.allclose(whole.describe(patches), chunked.describe(patches), atol=1e-6)
    assert whole.model_id == report["model_ids"]["fp32"]
    assert re.fullmatch(r"squeezebark-fp32:[0-9a-f]{12}", whole.model_id)
    int8 = OnnxDescriptor(out / "squeezebark.int8.onnx", threads=1)
    assert int8.model_id == report["model_ids"]["int8"] and int8.precision == "int8"
    assert whole.describe(np.zeros((0, 64, 64), np.uint8)).shape == (0, 128)


def test_bad_patches_are_refused(squeezebark_export):
    out, _ = squeezebark_export
    descriptor = OnnxDescriptor(out / "squeezebark.int8.onnx", threads=1)
    with pytest.raises(ValueError, match="uint8"):
        descriptor.describe(np.zeros((2, 64, 64), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        descriptor.describe(np.zeros((2, 32, 32), np.uint8))


def test_shipped_paths_and_missing_files_give_clear_errors(tmp_path):
    assert shipped_model_path("deepbark", "int8") == WEIGHTS_DIR / "deepbark.int8.onnx"
    assert shipped_model_path("squeezebark", "fp32") == WEIGHTS_DIR / "squeezebark.onnx"
    with pytest.raises(FileNotFoundError, match="barkid export"):
        shipped_model_path("no-such-model", "int8", must_exist=True)
    with pytest.raises(FileNotFoundError, match="barkid export"):
        OnnxDescriptor(tmp_path / "deepbark.int8.onnx")
    with pytest.raises(ValueError, match="precision"):
        shipped_model_path("deepbark", "fp16")
    not_onnx = tmp_path / "broken.onnx"
    not_onnx.write_bytes(b"\x00garbage")
    with pytest.raises(ValueError, match="not a loadable ONNX model"):
        OnnxDescriptor(not_onnx)


def test_patch_settings_come_from_the_export_report_beside_the_model(squeezebark_export, tmp_path):
    out, report = squeezebark_export
    # no training record: the patches a report without "patches" stands for
    assert report["patches"] == PATCHES_WHEN_UNRECORDED
    alone = tmp_path / "squeezebark.int8.onnx"
    shutil.copy(out / "squeezebark.int8.onnx", alone)
    assert patch_settings(alone) == PATCHES_WHEN_UNRECORDED  # no report beside it
    recorded = {"mode": "oriented", "orientation": "keypoint", "detect_sigma": 3.0}
    (tmp_path / "squeezebark.json").write_text(json.dumps({"patches": recorded}))
    # a report without "detect_contrast": OpenCV's default threshold
    assert OnnxDescriptor(alone).patches == {**recorded, "detect_contrast": 0.04, "detect_normalise": "none"}
    (tmp_path / "squeezebark.json").write_text("{not json")
    with pytest.raises(ValueError, match="export report"):
        patch_settings(alone)


def test_a_batch_of_patches_leaves_no_memory_behind_once_described():
    """ONNX Runtime keeps no memory arena: a full chunk's activations (~95 MB for the shipped
    DeepBark) are handed back after the call, so the service's base does not grow with its first
    photo (docs/decisions/working-pixels.md)."""
    script = """
import ctypes, json
from pathlib import Path
import numpy as np
from models.runtime import OnnxDescriptor, shipped_model_path

def rss_mb():
    return next(int(l.split()[1]) for l in Path("/proc/self/status").read_text().splitlines()
                if l.startswith("VmRSS:")) / 1024

descriptor = OnnxDescriptor(shipped_model_path("deepbark", "int8", must_exist=True), threads=1)
patches = np.random.default_rng(0).integers(0, 256, (descriptor.chunk, 64, 64), dtype=np.uint8)
libc = ctypes.CDLL("libc.so.6")
libc.mallopt(-3, 1 << 20)  # blocks of 1 MiB or more mapped on their own, as `barkid serve` has it
base = rss_mb()
out = [descriptor.describe(patches) for _ in range(2)]
libc.malloc_trim(0)
print(json.dumps({"growth_mb": rss_mb() - base, "same": bool(np.array_equal(out[0], out[1]))}))
"""
    result = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["same"]
    assert report["growth_mb"] < 20, report
