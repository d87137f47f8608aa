"""The trained models shipped in models/weights/: intact, within the size budget, usable by the
runtime alone, and documented by their export report."""

import json

import numpy as np
import pytest

from models.runtime import WEIGHTS_DIR, OnnxDescriptor, sha256_of

SIZE_BUDGET_BYTES = 60_000_000  # the shipped ONNX files together (docs/training.md)
SELECTION_RECORD = "selection.json"  # the evaluation record `auto` chooses by (tests/indexer/serving/test_backends.py)
REPORTS = sorted(p for p in WEIGHTS_DIR.glob("*.json") if p.name != SELECTION_RECORD)


def test_every_shipped_model_has_its_export_report_and_matches_its_hash():
    onnx_files = sorted(WEIGHTS_DIR.glob("*.onnx"))
    assert onnx_files, "no shipped model"
    listed = {}
    for path in REPORTS:
        report = json.loads(path.read_text())
        assert report["format"] == "barkid-descriptor/1" and report["name"] == path.stem
        for precision, entry in report["files"].items():
            listed[entry["file"]] = entry
            shipped = WEIGHTS_DIR / entry["file"]
            if shipped.is_file():
                assert sha256_of(shipped) == entry["sha256"] and shipped.stat().st_size == entry["bytes"]
        # the served precision is always shipped
        assert (WEIGHTS_DIR / report["files"]["int8"]["file"]).is_file()
    assert {p.name for p in onnx_files} <= set(listed), "an ONNX file without its export report"


def test_shipped_files_fit_the_size_budget():
    total = sum(p.stat().st_size for p in WEIGHTS_DIR.glob("*.onnx"))
    print(f"shipped ONNX files: {total / 1e6:.1f} MB")
    assert total <= SIZE_BUDGET_BYTES


@pytest.mark.parametrize("report_path", REPORTS, ids=[p.stem for p in REPORTS])
def test_shipped_models_were_trained_exported_checked_and_describe_unit_vectors(report_path):
    report = json.loads(report_path.read_text())
    assert report["parity_fp32"]["max_abs_diff"] < report["parity_fp32"]["limit"]
    agreement = report["int8"]["agreement"]
    assert agreement["cosine_mean"] > 0.99
    assert agreement["test_patch_map_drop"] <= 0.01  # int8 may lose at most 0.01 mAP
    assert report["training"]["checkpoint_step"] > 0 and report["training"]["validation_p1"] > 0.2
    # the service cuts a model's patches as its report says (models.runtime.patch_settings)
    assert report["patches"]["mode"] == "oriented"
    assert report["patches"]["orientation"] in ("keypoint", "structure")
    model = OnnxDescriptor(WEIGHTS_DIR / report["files"]["int8"]["file"], threads=1)
    patches = np.random.default_rng(0).integers(0, 256, (5, 64, 64), dtype=np.uint8)
    descriptors = model.describe(patches)
    assert descriptors.shape == (5, 128)
    assert np.allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-4)
