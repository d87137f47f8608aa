"""An exported fp32 descriptor graph back into torch, to start a fine-tune (`barkid train --init X.onnx`).

`barkid export` writes the network in eval mode with constant folding, so every batch norm that
follows a convolution is folded into it: the graph holds, for a convolution named like the torch
module (`trunk.layer2.0.shortcut.0`), the folded weight `<name>.weight` (C_out, C_in, k, k) and
the folded shift `<name>.weight_bias` (C_out,); convolutions without a batch norm keep
`<name>.bias`, the head `fc.weight` (128, 2048) and `fc.bias` (128,). The batch-norm statistics
themselves are gone.

`network_from_onnx` puts those weights into `build_network(arch)`: the folded weight into the
convolution, and into its batch norm an affine identity carrying the folded shift (running mean 0,
running variance 1 − eps, weight 1, bias = the shift). In eval mode the network then computes the
graph's descriptors (checked against onnxruntime on random patches before it is returned).

In train mode that network would not: a batch norm normalises by the batch's statistics, and the
identity's running statistics (0, 1) are not those of its input. `recalibrate_batchnorm` measures
each batch norm's input statistics on real patches and re-parameterises it so that its running
statistics are those, with the weight and bias changed to keep the eval-mode function exactly; train
mode on batches like the calibration patches then starts from (nearly) the same function.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import numpy_helper
from torch import nn

from models.networks import ARCHS, PATCH_SIZE, PatchDescriptor, build_network

# Nodes of a quantised graph (`barkid export`'s int8 file is QDQ; the others are onnxruntime's
# integer operator formats): their weights are int8, not the network's.
QUANTISED_OPS = frozenset({"QuantizeLinear", "DequantizeLinear", "DynamicQuantizeLinear", "QLinearConv",
                           "QLinearMatMul", "ConvInteger", "MatMulInteger"})
# torch ↔ onnxruntime agreement demanded of the imported network (as `barkid export` demands of an export).
PARITY_TOLERANCE = 1e-4
PARITY_PATCHES = 8


def network_from_onnx(path: str | Path, arch: str) -> PatchDescriptor:
    """The `arch` network holding the weights of the fp32 ONNX graph `path`, in eval mode.

    Each convolution followed by a batch norm gets the folded weight, its batch norm the affine
    identity that adds the folded shift (see the module docstring); other convolutions and the FC
    get their weights and biases as they are. The network's descriptors of random patches are
    compared with onnxruntime's (max |difference| < 1e-4) before it is returned.

    Raises FileNotFoundError for a missing file and ValueError, saying why, for a file that is not
    ONNX, a quantised (int8) graph, a graph whose initialisers do not cover the `arch` network
    (another architecture) or whose descriptors differ from the network's.
    """
    path = Path(path)
    if arch not in ARCHS:
        raise ValueError(f"unknown architecture {arch!r}; expected one of {ARCHS}")
    graph = _fp32_graph(path)
    initialisers = {tensor.name: tensor for tensor in graph.initializer}
    # weight initialiser → the Conv / Gemm node that applies it (its bias is the node's third input)
    layers = {node.input[1]: node for node in graph.node
              if node.op_type in ("Conv", "Gemm") and len(node.input) > 1 and node.input[1] in initialisers}

    net = build_network(arch)
    missing = _uncovered_weights(net, layers)
    if missing:
        hint = [other for other in ARCHS if other != arch and not _uncovered_weights(build_network(other), layers)]
        raise ValueError(f"{path} does not hold a {arch} network: {len(missing)} of its layer weights are not "
                         f"weights of the graph's Conv / Gemm nodes ({', '.join(missing[:3])}{', …' if len(missing) > 3 else ''})"
                         + (f"; the graph fits {hint[0]}" if hint else ""))

    state = _folded_state(path, arch, net, initialisers, layers)
    net.load_state_dict(state)
    net.eval()
    _check_parity(path, net)
    return net


def _fp32_graph(path: Path) -> onnx.GraphProto:
    """The graph of the ONNX file `path`, refused with the reason when missing, unreadable or
    quantised (int8 weights, not the network's)."""
    if not path.is_file():
        raise FileNotFoundError(f"ONNX file {path} not found")
    try:
        graph = onnx.load(str(path)).graph
    except Exception as error:  # onnx raises protobuf's own error types for a file that is not ONNX
        raise ValueError(f"{path} is not a readable ONNX file: {error}") from error
    quantised = sorted({node.op_type for node in graph.node} & QUANTISED_OPS)
    if quantised:
        fp32 = path.name.removesuffix(".onnx").removesuffix(".int8") + ".onnx"
        raise ValueError(f"{path} is a quantised graph ({', '.join(quantised)} nodes, int8 weights); "
                         f"the network's weights are only in the fp32 export, e.g. {fp32}")
    return graph


def _folded_state(path: Path, arch: str, net: PatchDescriptor, initialisers: dict, layers: dict) -> dict:
    """`net`'s state dict filled from the graph: each convolution's (folded) weight, its batch
    norm the identity carrying the folded shift, the other layers' weights and biases as stored."""
    state = {key: value.clone() for key, value in net.state_dict().items()}
    loaded: set[str] = set()

    def put(key: str, value: np.ndarray | torch.Tensor) -> None:
        value = torch.from_numpy(np.array(value, np.float32))
        if tuple(value.shape) != tuple(state[key].shape):
            raise ValueError(f"{path} does not hold a {arch} network: {key} is {tuple(value.shape)} in the graph, "
                             f"{tuple(state[key].shape)} in the network")
        state[key] = value
        loaded.add(key)

    batchnorm_after = {conv: bn for bn, conv in _conv_batchnorm_pairs(net).items()}
    modules = dict(net.named_modules())
    for name, module in modules.items():
        if not isinstance(module, (nn.Conv2d, nn.Linear)):
            continue
        node = layers[f"{name}.weight"]
        weight = _float_array(path, initialisers[node.input[1]])
        if isinstance(module, nn.Linear):
            weight = _gemm_weight(path, node, weight)
        elif node.op_type != "Conv":
            raise ValueError(f"{path}: {name}.weight is applied by a {node.op_type} node, not a Conv")
        bias = None
        if len(node.input) > 2 and node.input[2]:
            if node.input[2] not in initialisers:
                raise ValueError(f"{path}: the bias {node.input[2]!r} of {name} is computed in the graph, "
                                 "not stored (an export without constant folding?)")
            bias = _float_array(path, initialisers[node.input[2]])
        put(f"{name}.weight", weight)
        bn_name = batchnorm_after.get(name)
        if bn_name is not None:
            bn = modules[bn_name]
            channels = bn.num_features
            put(f"{bn_name}.weight", np.ones(channels))
            put(f"{bn_name}.bias", bias if bias is not None else np.zeros(channels))
            put(f"{bn_name}.running_mean", np.zeros(channels))
            put(f"{bn_name}.running_var", np.full(channels, 1.0 - bn.eps))
            if module.bias is not None:
                put(f"{name}.bias", np.zeros(channels))
        elif module.bias is not None:
            put(f"{name}.bias", bias if bias is not None else np.zeros(module.weight.shape[0]))
        elif bias is not None and np.any(bias):
            raise ValueError(f"{path}: {name} has a bias in the graph but neither a bias nor a batch norm "
                             "in the network")
    uncovered = [key for key in state if key not in loaded and not key.endswith("num_batches_tracked")]
    if uncovered:
        raise ValueError(f"{path} does not cover the {arch} network: nothing in the graph for "
                         f"{', '.join(uncovered[:3])}{', …' if len(uncovered) > 3 else ''}")
    return state


def recalibrate_batchnorm(net: nn.Module, patches: torch.Tensor, batch: int = 64) -> int:
    """Give every batch norm of `net` the running statistics of its input on `patches`, keeping
    the eval-mode function; returns the number of batch norms changed.

    patches: (N, 1, 64, 64) float raw 0–255 (the network's input), e.g. a few hundred training
    patches jittered as in training. They go through `net` in eval mode, `batch` at a time; a
    forward pre-hook on each batch norm accumulates the per-channel mean μ (C,) and the biased
    variance σ² (C,) of its input over the patches and the spatial positions (N·H·W values per
    channel — the statistics train mode normalises a batch by). Each batch norm, which computed
    y = (x − m)·a + b with a = w / sqrt(v + eps), then becomes running_mean μ, running_var σ²,
    weight a·sqrt(σ² + eps), bias b + (μ − m)·a: the same y in eval mode (up to rounding), and in
    train mode, where the batch's own mean and variance replace μ and σ², nearly the same y for
    batches whose statistics are near μ and σ² — so fine-tuning starts from the network's function
    rather than from one whose every layer is re-normalised. For the identity batch norms of
    `network_from_onnx` (m 0, v 1 − eps, w 1) that is weight sqrt(σ² + eps), bias b + μ.

    All statistics are measured in one eval pass before anything changes, so the layers' inputs are
    those of the network as it was. `net` keeps its train / eval mode.
    """
    if patches.dim() != 4 or tuple(patches.shape[1:]) != (1, PATCH_SIZE, PATCH_SIZE) or len(patches) < 2:
        raise ValueError(f"batch-norm calibration needs patches (N ≥ 2, 1, {PATCH_SIZE}, {PATCH_SIZE}), "
                         f"got {tuple(patches.shape)}")
    norms = [m for m in net.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    for bn in norms:
        if not (bn.affine and bn.track_running_stats):
            raise ValueError("batch-norm calibration needs affine batch norms with running statistics")
    if not norms:
        return 0
    sums: dict[nn.Module, list] = {bn: [0, 0.0, 0.0] for bn in norms}  # values per channel, Σx (C,), Σx² (C,)

    def record(bn: nn.Module, inputs: tuple) -> None:
        x = inputs[0].detach().double()
        dims = [d for d in range(x.dim()) if d != 1]
        entry = sums[bn]
        entry[0] += x.numel() // x.shape[1]
        entry[1] = entry[1] + x.sum(dim=dims)
        entry[2] = entry[2] + (x * x).sum(dim=dims)

    handles = [bn.register_forward_pre_hook(record) for bn in norms]
    was_training = net.training
    device = next(net.parameters()).device
    try:
        net.eval()
        with torch.no_grad():
            for start in range(0, len(patches), batch):
                net(patches[start:start + batch].to(device))
    finally:
        for handle in handles:
            handle.remove()
        net.train(was_training)
    with torch.no_grad():
        for bn in norms:
            count, total, squares = sums[bn]
            mean = total / count
            var = (squares / count - mean * mean).clamp_min(0.0)
            gain = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
            bn.bias.copy_(bn.bias.double() + (mean - bn.running_mean.double()) * gain)
            bn.weight.copy_(gain * torch.sqrt(var + bn.eps))
            bn.running_mean.copy_(mean)
            bn.running_var.copy_(var)
    return len(norms)


def _uncovered_weights(net: nn.Module, layers: dict) -> list[str]:
    """The weights of `net`'s convolutions and linear layers that no Conv / Gemm node of the graph applies."""
    return [f"{name}.weight" for name, module in net.named_modules()
            if isinstance(module, (nn.Conv2d, nn.Linear)) and f"{name}.weight" not in layers]


def _conv_batchnorm_pairs(net: PatchDescriptor) -> dict[str, str]:
    """{batch-norm name: name of the convolution whose output it normalises}, found by running one
    patch through `net` in eval mode and following which module's output each batch norm receives
    (the graph's data flow, not the order the modules were declared in)."""
    names = {module: name for name, module in net.named_modules()}
    produced: dict[int, tuple[torch.Tensor, nn.Module]] = {}  # id(output) → (output kept alive, module)
    pairs: dict[str, str] = {}

    def follow(module: nn.Module, inputs: tuple, output: torch.Tensor) -> None:
        if isinstance(module, nn.modules.batchnorm._BatchNorm) and inputs:
            source = produced.get(id(inputs[0]))
            if source is not None and source[0] is inputs[0] and isinstance(source[1], nn.Conv2d):
                pairs[names[module]] = names[source[1]]
        if isinstance(output, torch.Tensor):
            produced[id(output)] = (output, module)

    leaves = [module for module in net.modules() if not any(True for _ in module.children())]
    handles = [module.register_forward_hook(follow) for module in leaves]
    was_training = net.training
    try:
        net.eval()
        with torch.no_grad():
            net(torch.zeros(1, 1, PATCH_SIZE, PATCH_SIZE))
    finally:
        for handle in handles:
            handle.remove()
        net.train(was_training)
    return pairs


def _float_array(path: Path, tensor: onnx.TensorProto) -> np.ndarray:
    array = numpy_helper.to_array(tensor)
    if array.dtype != np.float32:
        raise ValueError(f"{path}: the initialiser {tensor.name} is {array.dtype}, not float32 "
                         "(the fp32 export is needed)")
    return array


def _gemm_weight(path: Path, node: onnx.NodeProto, weight: np.ndarray) -> np.ndarray:
    """The (out, in) weight of a torch Linear from the B input of the Gemm node that applies it."""
    attributes = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
    if node.op_type != "Gemm" or attributes.get("transA", 0) or attributes.get("alpha", 1.0) != 1.0 \
            or attributes.get("beta", 1.0) != 1.0:
        raise ValueError(f"{path}: {node.input[1]} is applied by a {node.op_type} node with {attributes}, "
                         "not a plain Gemm")
    return weight if attributes.get("transB", 0) else weight.T


def _check_parity(path: Path, net: PatchDescriptor) -> None:
    """onnxruntime and the imported `net` (eval mode) on random patches: max |difference| < 1e-4."""
    patches = np.random.default_rng(0).integers(0, 256, (PARITY_PATCHES, 1, PATCH_SIZE, PATCH_SIZE)).astype(np.float32)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    try:
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        inputs, outputs = [i.name for i in session.get_inputs()], [o.name for o in session.get_outputs()]
        expected = session.run([outputs[0]], {inputs[0]: patches})[0]
    except Exception as error:  # onnxruntime raises its own exception types for a graph it cannot run
        raise ValueError(f"{path} does not run under onnxruntime on (N, 1, {PATCH_SIZE}, {PATCH_SIZE}) "
                         f"float32 patches: {error}") from error
    with torch.no_grad():
        actual = net(torch.from_numpy(patches)).numpy()
    difference = float(np.abs(actual - expected).max()) if actual.shape == expected.shape else float("inf")
    if not difference < PARITY_TOLERANCE:
        raise ValueError(f"{path}: the {net.arch} network with the graph's weights differs from the graph by "
                         f"{difference:.3g} (limit {PARITY_TOLERANCE}); the graph is not a `barkid export` of it")
