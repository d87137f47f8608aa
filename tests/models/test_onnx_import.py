"""The shipped fp32 ONNX back into torch: same descriptors, batch-norm recalibration, re-export,
refusals, and `barkid train --init X.onnx`."""

import copy
import json

import numpy as np
import onnx
import pytest
import torch
from torch import nn

from models.data import BarkAlignedPoints, fixed_validation_pairs
from models.export import export_fp32
from models.networks import build_network
from models.onnx_import import network_from_onnx, recalibrate_batchnorm
from models.paths import resolve_recorded
from models.runtime import OnnxDescriptor, shipped_model_path
from models.train import cli
from models.validation import batched_pair_p1

from .conftest import SURFACES

DEEPBARK_ONNX = shipped_model_path("deepbark", "fp32", must_exist=True)
TINY_DEEPBARK = ["--arch", "deepbark", "--batch", "8", "--threads", "1"]


@pytest.fixture(scope="module")
def imported_deepbark():
    torch.set_num_threads(1)
    return network_from_onnx(DEEPBARK_ONNX, "deepbark")


@pytest.fixture(scope="module")
def train_patches(bark_aligned):
    """(160, 1, 64, 64) float patches of the fixture's training surfaces: 128 to calibrate, 32 others."""
    points = BarkAlignedPoints(bark_aligned, SURFACES["train"])
    patches = np.concatenate([array.reshape(-1, 64, 64) for array in points.arrays])
    chosen = np.random.default_rng(0).permutation(len(patches))[:160]
    return torch.from_numpy(patches[chosen][:, None].astype(np.float32))


def _in_train_mode(net):
    """A copy of `net` in train mode (batch statistics) whose forward passes leave its running
    statistics as they are (momentum 0)."""
    trained = copy.deepcopy(net).train()
    for module in trained.modules():
        if isinstance(module, nn.BatchNorm2d):
            module.momentum = 0.0
    return trained


def _cosines(a, b):
    return (a * b).sum(1) / (a.norm(dim=1) * b.norm(dim=1))


def test_imported_deepbark_gives_the_shipped_onnx_descriptors(imported_deepbark):
    patches = np.random.default_rng(1).integers(0, 256, (48, 64, 64), dtype=np.uint8)
    expected = OnnxDescriptor(DEEPBARK_ONNX, threads=1).describe(patches)
    assert not imported_deepbark.training
    with torch.no_grad():
        actual = imported_deepbark(torch.from_numpy(patches[:, None].astype(np.float32))).numpy()
    assert np.abs(actual - expected).max() < 1e-5  # measured 3.7e-7
    # the folded weights sit in the convolutions, each batch norm adds its folded shift only
    initialisers = {t.name: onnx.numpy_helper.to_array(t) for t in onnx.load(str(DEEPBARK_ONNX)).graph.initializer}
    state = imported_deepbark.state_dict()
    assert np.array_equal(state["trunk.layer2.0.shortcut.0.weight"].numpy(),
                          initialisers["trunk.layer2.0.shortcut.0.weight"])
    assert np.array_equal(state["trunk.layer2.0.shortcut.1.bias"].numpy(),
                          initialisers["trunk.layer2.0.shortcut.0.weight_bias"])
    norms = [m for m in imported_deepbark.modules() if isinstance(m, nn.BatchNorm2d)]
    assert len(norms) == 20
    for bn in norms:
        assert torch.equal(bn.weight, torch.ones_like(bn.weight))
        assert torch.equal(bn.running_mean, torch.zeros_like(bn.running_mean))


def test_recalibration_keeps_eval_mode_and_makes_train_mode_agree_with_it(imported_deepbark, train_patches):
    net = copy.deepcopy(imported_deepbark)
    calibration, others = train_patches[:128], train_patches[128:]
    with torch.no_grad():
        before, before_others = net(calibration), net(others)
        # the identity batch norms normalise a batch to statistics the network never saw
        assert _cosines(_in_train_mode(net)(calibration), before).mean() < 0.9  # measured 0.71

    assert recalibrate_batchnorm(net, calibration) == 20
    assert not net.training
    trained = _in_train_mode(net)
    with torch.no_grad():
        after, after_others = net(calibration), net(others)
        assert (after - before).abs().max() < 1e-5 and (after_others - before_others).abs().max() < 1e-5  # 2e-7
        # the calibration patches as one batch: the batch statistics are the running ones
        assert _cosines(trained(calibration), after).min() > 0.9999
        # other training patches, in batches of 16 like a step of 8 points
        cosines = torch.cat([_cosines(trained(others[s:s + 16]), after_others[s:s + 16]) for s in (0, 16)])
    assert cosines.mean() > 0.97 and cosines.min() > 0.95  # measured 0.986 mean, 0.976 min


def test_recalibration_without_batch_norms_changes_nothing():
    net = build_network("squeezebark").eval()
    before = copy.deepcopy(net.state_dict())
    assert recalibrate_batchnorm(net, torch.zeros(4, 1, 64, 64)) == 0
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    with pytest.raises(ValueError, match=r"\(N ≥ 2, 1, 64, 64\)"):
        recalibrate_batchnorm(net, torch.zeros(4, 64, 64))


def test_exporting_the_imported_deepbark_again_gives_the_same_graph(imported_deepbark, tmp_path):
    again = tmp_path / "deepbark.onnx"
    export_fp32(imported_deepbark, again)
    original = {t.name: onnx.numpy_helper.to_array(t) for t in onnx.load(str(DEEPBARK_ONNX)).graph.initializer}
    exported = {t.name: onnx.numpy_helper.to_array(t) for t in onnx.load(str(again)).graph.initializer}
    weights = [name for name in original if name.startswith(("trunk.", "fc."))]
    assert len(weights) == 42 and set(weights) <= set(exported)
    for name in weights:
        assert np.allclose(exported[name], original[name], rtol=1e-5, atol=1e-6), name
    patches = np.random.default_rng(2).integers(0, 256, (16, 64, 64), dtype=np.uint8)
    a = OnnxDescriptor(DEEPBARK_ONNX, threads=1).describe(patches)
    b = OnnxDescriptor(again, threads=1).describe(patches)
    assert np.abs(a - b).max() < 1e-5


def test_a_squeezebark_export_comes_back_with_its_exact_weights(tmp_path):
    torch.manual_seed(3)
    net = build_network("squeezebark").eval()
    export_fp32(net, tmp_path / "squeezebark.onnx")
    imported = network_from_onnx(tmp_path / "squeezebark.onnx", "squeezebark")
    for key, value in net.state_dict().items():
        assert torch.equal(imported.state_dict()[key], value), key


def test_wrong_arch_missing_initialisers_int8_and_non_onnx_files_are_refused(tmp_path):
    with pytest.raises(ValueError, match="does not hold a squeezebark network.*the graph fits deepbark"):
        network_from_onnx(DEEPBARK_ONNX, "squeezebark")
    with pytest.raises(ValueError, match="unknown architecture"):
        network_from_onnx(DEEPBARK_ONNX, "resnet50")
    with pytest.raises(ValueError, match="quantised graph.*fp32 export, e.g. deepbark.onnx"):
        network_from_onnx(shipped_model_path("deepbark", "int8"), "deepbark")

    model = onnx.load(str(DEEPBARK_ONNX))
    for name, message in (("fc.weight", r"does not hold a deepbark network: 1 of its layer weights .*\(fc.weight\)"),
                          ("trunk.layer3.1.conv2.weight_bias", "bias 'trunk.layer3.1.conv2.weight_bias' of "
                           "trunk.layer3.1.conv2 is computed in the graph, not stored")):
        cut = copy.deepcopy(model)
        kept = [t for t in cut.graph.initializer if t.name != name]
        del cut.graph.initializer[:]
        cut.graph.initializer.extend(kept)
        path = tmp_path / f"without-{name}.onnx"
        onnx.save(cut, str(path))
        with pytest.raises(ValueError, match=message):
            network_from_onnx(path, "deepbark")

    (tmp_path / "text.onnx").write_text("not a graph")
    with pytest.raises(ValueError, match="not a readable ONNX file"):
        network_from_onnx(tmp_path / "text.onnx", "deepbark")
    with pytest.raises(FileNotFoundError):
        network_from_onnx(tmp_path / "absent.onnx", "deepbark")


def test_train_init_from_the_shipped_onnx_starts_at_its_p1_and_records_it(bark_aligned, tmp_path, capsys):
    scratch, tuned = tmp_path / "scratch", tmp_path / "tuned"
    assert cli([str(bark_aligned), str(scratch), *TINY_DEEPBARK, "--steps", "1"]) == 0
    # lr 0: the first validation measures the function the run starts from
    assert cli([str(bark_aligned), str(tuned), *TINY_DEEPBARK, "--steps", "1", "--lr", "0",
                "--init", str(DEEPBARK_ONNX)]) == 0
    p1 = lambda run: json.loads((run / "log.json").read_text())["history"][0]["val_p1"]
    validation = fixed_validation_pairs(BarkAlignedPoints(bark_aligned, SURFACES["validation"]), 0, None)
    onnx_p1 = batched_pair_p1(OnnxDescriptor(DEEPBARK_ONNX, threads=1).describe(
        validation.reshape(-1, 64, 64)).reshape(len(validation), 2, -1))
    assert p1(tuned) == onnx_p1 >= p1(scratch)  # measured 1.0 and 0.5

    log = json.loads((tuned / "log.json").read_text())
    assert log["conf"]["init"] == str(DEEPBARK_ONNX)
    assert log["init"]["format"] == "onnx" and log["init"]["path"] == "models/weights/deepbark.onnx"
    assert resolve_recorded(log["init"]["path"]) == DEEPBARK_ONNX.resolve()
    assert log["init"]["batchnorm_layers"] == 20 and log["init"]["batchnorm_calibration_patches"] == 256
    last = torch.load(tuned / "last.pt", weights_only=False)
    assert last["init"] == log["init"]
    # the calibration draws from generators of its own: the sampler and the jitter go on as from scratch
    first = torch.load(scratch / "last.pt", weights_only=False)
    assert first["sampler"]["rng"] == last["sampler"]["rng"]
    assert torch.equal(first["rng"]["augment"], last["rng"]["augment"])

    assert cli([str(bark_aligned), str(tuned), *TINY_DEEPBARK, "--steps", "2", "--lr", "0",
                "--init", str(DEEPBARK_ONNX), "--resume"]) == 0
    assert json.loads((tuned / "log.json").read_text())["init"] == log["init"]

    int8 = shipped_model_path("deepbark", "int8")
    assert cli([str(bark_aligned), str(tmp_path / "int8"), *TINY_DEEPBARK, "--steps", "1", "--init", str(int8)]) == 2
    err = capsys.readouterr().err
    assert "--init: " in err and "quantised graph" in err
    assert not (tmp_path / "int8").exists()
