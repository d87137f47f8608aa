"""DeepBark and SqueezeBark: the thesis's two patch descriptors (§2.7, tables A.1 and A.2).

Both take a batch of grey 64×64 patches as raw 0–255 floats, shape (N, 1, 64, 64), and return
l2-normalised 128-d descriptors (N, 128). The input scaling (x − 127.5) / 128 and the repeat of
the grey channel to the 3 channels of the ImageNet trunks happen inside the model, so that the
exported ONNX graph carries its own preprocessing (docs/CONTRACTS.md, `models.runtime`).

- DeepBark: a ResNet-18 trunk (conv1 7×7/2, max pool, 4 stages of 2 basic blocks, with batch
  norm after every convolution and 1×1 projection shortcuts where a stage halves the map);
  average pool and classifier removed; the final 512×2×2 map flattened (2048) → FC 128, no
  activation → l2 norm.
- SqueezeBark: a SqueezeNet 1.1 trunk (conv1 3×3/2, max pools, 8 Fire modules); its final 1×1
  classifier convolution and average pool removed; an extra 2×2 max pool brings 512×4×4 to
  512×2×2 (2048) → FC 128 → l2 norm.

Spatial sizes follow the tables: 64 → 32 (conv1) → 16 (max pool) → … → 2. For SqueezeBark this
needs conv1 padded by 1 (torchvision's SqueezeNet 1.1 uses no padding, which gives 31 → 15 → 7 →
3 and no 2×2 map at the end; the table's 32×32 / 16×16 / 8×8 / 4×4 sizes are only reached with
padding 1 and ceil-mode pools).

The thesis started from ImageNet weights; none are available here (no torchvision, no
downloads), so both trunks start from the usual He initialisation.

Parameter counts: the thesis's 10,994,880 (DeepBark) and 719,552 (SqueezeBark) are the weights
of the convolutions listed in tables A.1 / A.2 alone — no biases, no batch norm, and, for
ResNet-18, not the three 1×1 projection shortcuts (172,032 weights) that the tables leave out.
`thesis_conv_weight_count` reproduces that count; `parameter_count` gives the real total.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

ARCHS = ("deepbark", "squeezebark")
PATCH_SIZE = 64
DESCRIPTOR_DIM = 128
FLAT_FEATURES = 512 * 2 * 2  # the final 512×2×2 feature map of either trunk

# The published counts (§2.7): weights of the table rows' convolutions only.
THESIS_CONV_WEIGHTS = {"deepbark": 10_994_880, "squeezebark": 719_552}


class GreyToTrunkInput(nn.Module):
    """Raw grey patches (N, 1, 64, 64) in 0–255 → (N, 3, 64, 64) scaled (x − 127.5) / 128."""

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        scaled = (patches - 127.5) / 128.0
        return torch.cat([scaled, scaled, scaled], dim=1)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3×3 conv + BN, identity or 1×1/stride-2 projection shortcut."""

    def __init__(self, in_channels: int, out_channels: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + self.shortcut(x))


class ResNet18Trunk(nn.Module):
    """ResNet-18 without average pool and classifier: (N, 3, 64, 64) → (N, 512, 2, 2)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        stages = []
        in_channels = 64
        for out_channels, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            stages.append(nn.Sequential(BasicBlock(in_channels, out_channels, stride),
                                        BasicBlock(out_channels, out_channels, 1)))
            in_channels = out_channels
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


class Fire(nn.Module):
    """SqueezeNet Fire module: 1×1 squeeze, then 1×1 and 3×3 expands concatenated."""

    def __init__(self, in_channels: int, squeeze: int, expand1x1: int, expand3x3: int) -> None:
        super().__init__()
        self.squeeze = nn.Conv2d(in_channels, squeeze, 1)
        self.expand1x1 = nn.Conv2d(squeeze, expand1x1, 1)
        self.expand3x3 = nn.Conv2d(squeeze, expand3x3, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = F.relu(self.squeeze(x))
        return torch.cat([F.relu(self.expand1x1(s)), F.relu(self.expand3x3(s))], dim=1)


class SqueezeNet11Trunk(nn.Module):
    """SqueezeNet 1.1 features plus the thesis's 2×2 max pool: (N, 3, 64, 64) → (N, 512, 2, 2)."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 64, 3, 2, 1), nn.ReLU(),                          # Conv1: 32×32×64
            nn.MaxPool2d(3, 2, ceil_mode=True),                           # Maxpool1: 16×16
            Fire(64, 16, 64, 64), Fire(128, 16, 64, 64),                  # Conv2, Conv3
            nn.MaxPool2d(3, 2, ceil_mode=True),                           # Maxpool2: 8×8
            Fire(128, 32, 128, 128), Fire(256, 32, 128, 128),             # Conv4, Conv5
            nn.MaxPool2d(3, 2, ceil_mode=True),                           # Maxpool3: 4×4
            Fire(256, 48, 192, 192), Fire(384, 48, 192, 192),             # Conv6, Conv7
            Fire(384, 64, 256, 256), Fire(512, 64, 256, 256),             # Conv8, Conv9
            nn.MaxPool2d(2, 2),                                           # Maxpool4: 2×2×512
        )
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_uniform_(module.weight, nonlinearity="relu")
                nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)


class PatchDescriptor(nn.Module):
    """Trunk + FC 2048→128 (no activation) + l2 norm, with the grey-input preprocessing inside.

    forward: patches (N, 1, 64, 64) float, raw 0–255 → descriptors (N, 128) float, unit norm.
    """

    def __init__(self, arch: str) -> None:
        super().__init__()
        if arch not in ARCHS:
            raise ValueError(f"unknown architecture {arch!r}; expected one of {ARCHS}")
        self.arch = arch
        self.prepare = GreyToTrunkInput()
        self.trunk = ResNet18Trunk() if arch == "deepbark" else SqueezeNet11Trunk()
        self.fc = nn.Linear(FLAT_FEATURES, DESCRIPTOR_DIM)

    def features(self, patches: torch.Tensor) -> torch.Tensor:
        """(N, 1, 64, 64) raw → the trunk's final map (N, 512, 2, 2)."""
        if not torch.jit.is_tracing() and (patches.dim() != 4 or tuple(patches.shape[1:]) != (1, PATCH_SIZE, PATCH_SIZE)):
            raise ValueError(f"expected patches of shape (N, 1, {PATCH_SIZE}, {PATCH_SIZE}), "
                             f"got {tuple(patches.shape)}")
        return self.trunk(self.prepare(patches))

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        v = self.fc(torch.flatten(self.features(patches), 1))
        # v / max(‖v‖, eps), written out: F.normalize exports with an Expand node that
        # onnxruntime's symbolic shape inference (quantisation pre-processing) cannot follow.
        return v / v.norm(p=2, dim=1, keepdim=True).clamp_min(1e-12)


class DeepBark(PatchDescriptor):
    """ResNet-18 descriptor of table A.1."""

    def __init__(self) -> None:
        super().__init__("deepbark")


class SqueezeBark(PatchDescriptor):
    """SqueezeNet 1.1 descriptor of table A.2."""

    def __init__(self) -> None:
        super().__init__("squeezebark")


def build_network(arch: str) -> PatchDescriptor:
    """A fresh (randomly initialised) network of the named architecture."""
    if arch not in ARCHS:
        raise ValueError(f"unknown architecture {arch!r}; expected one of {ARCHS}")
    return DeepBark() if arch == "deepbark" else SqueezeBark()


def parameter_count(module: nn.Module) -> int:
    """All trainable parameters (weights, biases, batch-norm affine), FC included."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def thesis_conv_weight_count(net: PatchDescriptor) -> int:
    """The thesis's count: weights of the trunk's convolutions as listed in tables A.1 / A.2.

    Excludes biases, batch norm, the FC layer and the ResNet 1×1 projection shortcuts, which the
    tables do not list; this reproduces the §2.7 figures 10,994,880 and 719,552.
    """
    total = 0
    for name, module in net.trunk.named_modules():
        if isinstance(module, nn.Conv2d) and ".shortcut." not in f".{name}.":
            total += module.weight.numel()
    return total
