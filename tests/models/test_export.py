"""ONNX export: torch parity, dynamic batch, int8 quantisation and agreement, the report, the CLI."""

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

import models.export
from models.export import MACHINE_METADATA, cli, export_network, sample_patches, strip_machine_metadata_file
from models.networks import build_network
from models.train import cli as train_cli
from models.validation import patch_retrieval_map


def _session(path):
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def test_fp32_export_matches_torch_and_takes_any_batch(squeezebark_export, bark_aligned):
    out, report = squeezebark_export
    assert report["exporter"] == "dynamo"
    assert report["parity_fp32"]["patches"] == 256 and report["parity_fp32"]["max_abs_diff"] < 1e-4
    session = _session(out / "squeezebark.onnx")
    assert [i.name for i in session.get_inputs()] == ["patches"]
    assert [o.name for o in session.get_outputs()] == ["descriptors"]
    patches = sample_patches(bark_aligned, 7, seed=9)
    for batch in (1, 7):
        x = patches[:batch, None].astype(np.float32)
        (descriptors,) = session.run(["descriptors"], {"patches": x})
        assert descriptors.shape == (batch, 128)
        assert np.allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)


def test_exported_files_name_no_path_of_the_exporting_machine(squeezebark_export):
    out, _ = squeezebark_export
    source = str(Path(__file__).resolve().parents[2]).encode()
    for name in ("squeezebark.onnx", "squeezebark.int8.onnx"):
        model = onnx.load(str(out / name))
        assert not any(n.doc_string or any(p.key in MACHINE_METADATA for p in n.metadata_props)
                       for n in model.graph.node), name
        assert source not in (out / name).read_bytes(), name


def test_stripping_the_metadata_keeps_the_outputs_bit_identical(squeezebark_export, tmp_path):
    out, _ = squeezebark_export
    model = onnx.load(str(out / "squeezebark.onnx"))
    model.graph.node[0].doc_string = "File \"/somewhere/models/networks.py\", line 1"
    model.graph.node[0].metadata_props.add(key="pkg.torch.onnx.stack_trace", value="File \"/somewhere\"")
    traced, stripped = tmp_path / "traced.onnx", tmp_path / "stripped.onnx"
    onnx.save(model, str(traced))
    onnx.save(model, str(stripped))
    assert strip_machine_metadata_file(stripped) == 2 and b"/somewhere" not in stripped.read_bytes()
    patches = np.random.default_rng(3).integers(0, 256, (9, 1, 64, 64)).astype(np.float32)
    (a,), (b,) = (_session(p).run(["descriptors"], {"patches": patches}) for p in (traced, stripped))
    assert a.tobytes() == b.tobytes()


def test_int8_model_is_quantised_runs_and_agrees_with_fp32(squeezebark_export, bark_aligned):
    out, report = squeezebark_export
    ops = {node.op_type for node in onnx.load(str(out / "squeezebark.int8.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    assert (out / "squeezebark.int8.onnx").stat().st_size < 0.4 * (out / "squeezebark.onnx").stat().st_size
    patches = sample_patches(bark_aligned, 32, seed=11)[:, None].astype(np.float32)
    fp32 = _session(out / "squeezebark.onnx").run(["descriptors"], {"patches": patches})[0]
    int8 = _session(out / "squeezebark.int8.onnx").run(["descriptors"], {"patches": patches})[0]
    cosine = np.sum(fp32 * int8, axis=1)
    assert cosine.min() > 0.9
    agreement = report["int8"]["agreement"]
    assert agreement["cosine_mean"] > 0.9 and agreement["patches"] == 256
    assert 0.0 <= agreement["validation_p1_int8"] <= 1.0
    # the held-out test point (one surface of 12 points, all 12 views) gives fp32 and int8 mAP
    assert agreement["test_points"] == 12 and agreement["test_views"] == 12
    for precision in ("fp32", "int8"):
        assert 0.0 < agreement[f"test_patch_map_{precision}"] <= 1.0
    assert agreement["test_patch_map_drop"] == agreement["test_patch_map_fp32"] - agreement["test_patch_map_int8"]


def test_report_records_hashes_and_the_io_spec(squeezebark_export):
    out, report = squeezebark_export
    on_disk = json.loads((out / "squeezebark.json").read_text())
    assert on_disk == report
    for precision, entry in report["files"].items():
        digest = hashlib.sha256((out / entry["file"]).read_bytes()).hexdigest()
        assert entry["sha256"] == digest
        assert report["model_ids"][precision] == f"squeezebark-{precision}:{digest[:12]}"
    assert report["input"]["shape"] == ["N", 1, 64, 64] and report["output"]["shape"] == ["N", 128]
    assert not list(out.glob(".export-*"))  # the scratch folder is gone


def test_cli_exports_a_trained_deepbark_checkpoint_with_its_training_summary(bark_aligned, tmp_path, capsys):
    run, out = tmp_path / "run", tmp_path / "weights"
    assert train_cli([str(bark_aligned), str(run), "--arch", "deepbark", "--steps", "1", "--batch", "8",
                      "--threads", "2"]) == 0
    # No --calibration: the training data recorded in the checkpoint is used.
    assert cli([str(run / "best.pt"), str(out), "--calibration-patches", "32"]) == 0
    report = json.loads((out / "deepbark.json").read_text())
    assert report["arch"] == "deepbark" and report["parity_fp32"]["max_abs_diff"] < 1e-4
    assert report["training"]["checkpoint_step"] == 1 and report["training"]["status"] == "step-budget"
    assert report["int8"]["calibration_patches"] == 32
    assert report["int8"]["agreement"]["cosine_mean"] > 0.9
    # The exported graph holds the checkpoint's weights.
    checkpoint = torch.load(run / "best.pt", weights_only=False)
    net = build_network("deepbark")
    net.load_state_dict(checkpoint["model"])
    patches = sample_patches(bark_aligned, 4, seed=5)
    with torch.no_grad():
        expected = net.eval()(torch.from_numpy(patches[:, None].astype(np.float32))).numpy()
    got = _session(out / "deepbark.onnx").run(["descriptors"], {"patches": patches[:, None].astype(np.float32)})[0]
    assert np.abs(got - expected).max() < 1e-4
    assert "parity" in capsys.readouterr().out


def test_cli_refuses_a_file_that_is_not_a_checkpoint_and_writes_nothing(tmp_path, capsys):
    bogus = tmp_path / "best.pt"
    bogus.write_bytes(b"not a checkpoint")
    assert cli([str(bogus), str(tmp_path / "weights")]) == 2
    assert "checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "weights").exists()


def test_torchscript_exporter_also_gives_parity(bark_aligned, tmp_path):
    torch.manual_seed(2)
    report = export_network(build_network("squeezebark"), tmp_path, calibration_data=bark_aligned,
                            calibration_patches=16, exporter="legacy")
    assert report["exporter"] == "legacy" and report["parity_fp32"]["max_abs_diff"] < 1e-4
    assert report["int8"]["agreement"]["cosine_mean"] > 0.9


def test_a_failed_parity_check_writes_nothing(bark_aligned, tmp_path, monkeypatch):
    monkeypatch.setattr(models.export, "PARITY_TOLERANCE", -1.0)  # no export can pass this
    out = tmp_path / "weights"
    with pytest.raises(RuntimeError, match="nothing written"):
        export_network(build_network("squeezebark"), out, calibration_data=bark_aligned, calibration_patches=8)
    assert not out.exists()


def test_patch_retrieval_map_is_one_for_separated_points_and_halves_a_query_beaten_by_a_negative():
    rng = np.random.default_rng(0)
    centres = np.linalg.qr(rng.normal(size=(16, 16)))[0][:4]  # 4 orthonormal point directions
    views = centres[:, None, :] + 0.01 * rng.normal(size=(4, 3, 16))
    views /= np.linalg.norm(views, axis=2, keepdims=True)
    assert patch_retrieval_map(views) == 1.0
    # Two points, two views each, on the unit circle: a1 = (1, 0), a2 = (.8, .6), b1 = (.6, .8),
    # b2 = (0, 1). a2's nearest is b1 (0.96 > 0.8), so its relevant a1 comes second: AP 1/2; the
    # same for b1; a1 and b2 find their own view first: AP 1. mAP = 0.75.
    circle = np.array([[[1.0, 0.0], [0.8, 0.6]], [[0.6, 0.8], [0.0, 1.0]]], np.float32)
    assert abs(patch_retrieval_map(circle) - 0.75) < 1e-6
