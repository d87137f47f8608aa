"""DeepBark / SqueezeBark shapes, normalisation, in-graph preprocessing and the thesis's counts."""

import pytest
import torch
from torch.nn import functional as F

from models.networks import ARCHS, THESIS_CONV_WEIGHTS, build_network, parameter_count, thesis_conv_weight_count

torch.set_num_threads(2)


@pytest.mark.parametrize("arch", ARCHS)
def test_descriptors_are_128_d_unit_vectors_from_a_512x2x2_map(arch):
    torch.manual_seed(0)
    net = build_network(arch).eval()
    patches = torch.rand(5, 1, 64, 64) * 255
    with torch.no_grad():
        descriptors = net(patches)
        features = net.features(patches)
    assert descriptors.shape == (5, 128) and descriptors.dtype == torch.float32
    assert torch.allclose(descriptors.norm(dim=1), torch.ones(5), atol=1e-5)
    assert features.shape == (5, 512, 2, 2)


@pytest.mark.parametrize("arch", ARCHS)
def test_the_model_scales_raw_grey_and_repeats_it_to_three_channels(arch):
    torch.manual_seed(1)
    net = build_network(arch).eval()
    raw = torch.randint(0, 256, (3, 1, 64, 64)).float()
    by_hand = ((raw - 127.5) / 128).repeat(1, 3, 1, 1)
    with torch.no_grad():
        expected = F.normalize(net.fc(torch.flatten(net.trunk(by_hand), 1)), dim=1)
        assert torch.allclose(net(raw), expected, atol=1e-6)


def test_parameter_counts_match_the_thesis_tables():
    deepbark, squeezebark = build_network("deepbark"), build_network("squeezebark")
    # §2.7: 10,994,880 and 719,552 = weights of the convolutions listed in tables A.1 / A.2.
    assert thesis_conv_weight_count(deepbark) == THESIS_CONV_WEIGHTS["deepbark"] == 10_994_880
    assert thesis_conv_weight_count(squeezebark) == THESIS_CONV_WEIGHTS["squeezebark"] == 719_552
    # Real totals: + BN, conv biases, ResNet projection shortcuts (172,032) and FC 2048×128 + 128.
    assert parameter_count(deepbark) == 11_438_784
    assert parameter_count(squeezebark) == 984_768
    assert parameter_count(deepbark.fc) == 2048 * 128 + 128


def test_spatial_sizes_follow_tables_a1_and_a2():
    sizes = {}
    deepbark = build_network("deepbark").eval()
    for name in ("conv1", "maxpool", "layer1", "layer2", "layer3", "layer4"):
        getattr(deepbark.trunk, name).register_forward_hook(
            lambda m, i, o, name=name: sizes.__setitem__(("deepbark", name), tuple(o.shape[1:])))
    squeezebark = build_network("squeezebark").eval()
    pools = [m for m in squeezebark.trunk.features if isinstance(m, torch.nn.MaxPool2d)]
    for k, pool in enumerate(pools, 1):
        pool.register_forward_hook(lambda m, i, o, k=k: sizes.__setitem__(("squeezebark", k), tuple(o.shape[1:])))
    squeezebark.trunk.features[0].register_forward_hook(
        lambda m, i, o: sizes.__setitem__(("squeezebark", "conv1"), tuple(o.shape[1:])))
    with torch.no_grad():
        deepbark(torch.zeros(1, 1, 64, 64))
        squeezebark(torch.zeros(1, 1, 64, 64))
    assert sizes[("deepbark", "conv1")] == (64, 32, 32)
    assert sizes[("deepbark", "maxpool")] == (64, 16, 16)
    assert sizes[("deepbark", "layer2")] == (128, 8, 8)
    assert sizes[("deepbark", "layer3")] == (256, 4, 4)
    assert sizes[("deepbark", "layer4")] == (512, 2, 2)
    assert sizes[("squeezebark", "conv1")] == (64, 32, 32)
    assert [sizes[("squeezebark", k)] for k in (1, 2, 3, 4)] == [(64, 16, 16), (128, 8, 8), (256, 4, 4), (512, 2, 2)]


def test_wrong_input_shape_and_unknown_arch_are_refused():
    net = build_network("squeezebark")
    with pytest.raises(ValueError, match=r"\(N, 1, 64, 64\)"):
        net(torch.zeros(2, 3, 64, 64))
    with pytest.raises(ValueError, match="unknown architecture"):
        build_network("resnet50")
