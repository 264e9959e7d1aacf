"""ResNet backbones: torchvision/pytracking key layout, strides, deep stem, dilation, tiny widths."""

from __future__ import annotations

import json

import pytest
import torch

from fusion_adapter.nn import ResNet, resnet18, resnet34, resnet50, resnet101
from tests.helpers import DATA

SHAPES = DATA / "pytracking_state_dict_shapes.json"


def _backbone_shapes(network: str) -> dict[str, list[int]]:
    table = json.loads(SHAPES.read_text())[network]
    prefix = "feature_extractor."
    return {k[len(prefix):]: v for k, v in table.items() if k.startswith(prefix)}


@pytest.mark.parametrize("network,builder", [("tomp50", resnet50), ("tomp101", resnet101), ("dimp18", resnet18)])
def test_keys_and_shapes_match_pytracking(network, builder):
    shapes = {k: list(v.shape) for k, v in builder().state_dict().items()}
    assert shapes == _backbone_shapes(network)


def test_resnet34_block_counts():
    net = resnet34(num_classes=None)
    assert [len(getattr(net, f"layer{i}")) for i in range(1, 5)] == [3, 4, 6, 3]


def test_output_dict_strides_and_channels():
    net = resnet18(base_width=8, layers=(1, 1, 1, 1), num_classes=None, output_layers=["layer3", "conv1", "layer2"])
    out = net(torch.rand(2, 3, 64, 64))
    assert list(out) == ["layer3", "conv1", "layer2"]
    assert out["conv1"].shape == (2, 8, 32, 32)
    assert out["layer2"].shape == (2, 16, 8, 8)
    assert out["layer3"].shape == (2, 32, 4, 4)
    assert net.out_stride("layer3") == 16 and net.out_channels("layer3") == 32
    assert list(net(torch.rand(1, 3, 64, 64), ["layer1"])) == ["layer1"]


def test_bottleneck_layer3_is_stride_16():
    net = resnet50(base_width=8, layers=(1, 1, 1, 1), num_classes=None)
    assert net(torch.rand(1, 3, 64, 64))["layer3"].shape == (1, 128, 4, 4)


def test_deep_stem_keys_and_output_stride_16():
    net = resnet50(deep_stem=True, stem_width=8, base_width=8, layers=(1, 1, 2, 2), output_stride=16,
                   num_classes=None, output_layers=["layer3", "layer4"])
    keys = [k for k in net.state_dict() if k.startswith("conv1.") and k.endswith("weight")]
    assert keys == ["conv1.0.weight", "conv1.1.weight", "conv1.3.weight", "conv1.4.weight", "conv1.6.weight"]
    assert net.conv1[6].out_channels == 16 and net.bn1.num_features == 16
    out = net(torch.rand(1, 3, 64, 64))
    assert out["layer3"].shape[-2:] == out["layer4"].shape[-2:] == (4, 4)
    assert net.out_stride("layer4") == 16
    assert net.layer4[0].conv2.dilation == (1, 1) and net.layer4[1].conv2.dilation == (2, 2)


def test_output_stride_8_dilates_layer3():
    net = resnet18(base_width=8, layers=(1, 1, 2, 1), output_stride=8, num_classes=None, output_layers=["layer4"])
    assert net(torch.rand(1, 3, 64, 64))["layer4"].shape[-2:] == (8, 8)


def test_fc_output():
    net = resnet18(base_width=8, layers=(1, 1, 1, 1), num_classes=5, output_layers=["fc"])
    assert net(torch.rand(2, 3, 32, 32))["fc"].shape == (2, 5)


def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="unknown ResNet output layer 'layer5'"):
        resnet18(output_layers=["layer5"])
    with pytest.raises(ValueError, match="needs num_classes"):
        resnet18(num_classes=None, output_layers=["fc"])
    with pytest.raises(ValueError, match="output_stride"):
        resnet18(output_stride=4)
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        resnet18(base_width=8, layers=(1, 1, 1, 1))(torch.rand(1, 1, 32, 32))
    assert isinstance(resnet18(), ResNet)
