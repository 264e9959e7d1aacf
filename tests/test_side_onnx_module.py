"""The 'onnx' and 'module' side branches, and several branches feeding one adapter."""

from __future__ import annotations

import copy
import warnings

import numpy as np
import onnx
import pytest
import torch
import torch.nn.functional as F
from onnx import TensorProto, helper, numpy_helper
from torch import nn

import fusion_adapter as fa
from fusion_adapter.side import FeatureInfo, run_sides, side_dims

IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def _conv_model(path, weight: np.ndarray, *, in_shape, squeeze: bool = False, in_channels: int = 3) -> None:
    """An ONNX file with one stride-2 3x3 convolution + ReLU (optionally a single-channel (N,h,w) output)."""
    out_c = weight.shape[0]
    nodes = [
        helper.make_node("Conv", ["image", "w"], ["conv"], kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["conv"], ["features" if not squeeze else "relu"]),
    ]
    initializers = [numpy_helper.from_array(weight, "w")]
    out_shape = ["N", out_c, "h", "w"]
    if squeeze:
        initializers.append(numpy_helper.from_array(np.array([1], dtype=np.int64), "axes"))
        nodes.append(helper.make_node("Squeeze", ["relu", "axes"], ["features"]))
        out_shape = ["N", "h", "w"]
    graph = helper.make_graph(
        nodes,
        "side",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [*in_shape[:1], in_channels, *in_shape[1:]])],
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, out_shape)],
        initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))


@pytest.fixture()
def weight() -> np.ndarray:
    return np.random.default_rng(0).standard_normal((4, 3, 3, 3)).astype(np.float32)


def _expected(images: torch.Tensor, weight: np.ndarray) -> torch.Tensor:
    rgb = images * IMAGENET_STD + IMAGENET_MEAN  # the branch's default normalisation is ImageNet's too
    own = (rgb - IMAGENET_MEAN) / IMAGENET_STD
    return F.relu(F.conv2d(own, torch.from_numpy(weight), stride=2, padding=1))


def test_dynamic_onnx_model_reads_metadata_and_matches_torch(tmp_path, weight) -> None:
    path = tmp_path / "side.onnx"
    _conv_model(path, weight, in_shape=["N", "H", "W"])
    side = fa.side_branches.create("onnx", path=path)
    assert side.feature_info == [FeatureInfo(4, 2, "features")]
    assert side.input_name == "image" and side.output_names == ["features"]
    images = torch.randn(3, 3, 20, 24)
    out = side(images)
    assert out.shape == (3, 4, 10, 12) and out.dtype == torch.float32 and out.device == images.device
    assert not out.requires_grad and not side.training and len(list(side.parameters())) == 0
    assert torch.allclose(out, _expected(images, weight), atol=1e-5)
    clone = copy.deepcopy(side)
    assert torch.allclose(clone(images), out)


def test_fixed_size_model_resizes_or_says_why_not(tmp_path, weight) -> None:
    path = tmp_path / "fixed.onnx"
    _conv_model(path, weight, in_shape=[1, 32, 32])
    side = fa.side_branches.create("onnx", path=path)
    assert side.feature_info[0].stride == 2
    out = side(torch.randn(2, 3, 48, 40))  # fixed batch 1: run per sample; resized to 32x32
    assert out.shape == (2, 4, 16, 16)
    strict = fa.side_branches.create("onnx", path=path, resize=False)
    with pytest.raises(ValueError, match=r"takes 32x32 images, got 48x40; create the branch with resize=True"):
        strict(torch.randn(1, 3, 48, 40))
    assert strict(torch.randn(1, 3, 32, 32)).shape == (1, 4, 16, 16)


def test_wrong_channel_count_and_missing_file_are_clear(tmp_path, weight) -> None:
    path = tmp_path / "gray.onnx"
    _conv_model(path, weight[:, :1], in_shape=["N", "H", "W"], in_channels=1)
    with pytest.raises(ValueError, match="1-channel input but tracker images are RGB"):
        fa.side_branches.create("onnx", path=path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        fa.side_branches.create("onnx", path=tmp_path / "absent.onnx")
    rgb = tmp_path / "rgb.onnx"
    _conv_model(rgb, weight, in_shape=["N", "H", "W"])
    with pytest.raises(ValueError, match=r"no output 'depth'; the model has \['features'\]"):
        fa.side_branches.create("onnx", path=rgb, outputs=["depth"])
    side = fa.side_branches.create("onnx", path=rgb)
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        side(torch.randn(1, 4, 16, 16))


def test_single_channel_output_and_cuda_fallback(tmp_path, weight) -> None:
    path = tmp_path / "depth.onnx"
    _conv_model(path, weight[:1], in_shape=["N", "H", "W"], squeeze=True)
    import onnxruntime as ort

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        side = fa.side_branches.create("onnx", path=path, device="cuda")
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        assert any("CUDAExecutionProvider" in str(w.message) for w in caught)
    assert side.feature_info == [FeatureInfo(1, 2, "features")]
    assert side(torch.randn(2, 3, 16, 16)).shape == (2, 1, 8, 8)


def test_module_branch_wraps_a_user_module() -> None:
    net = nn.Conv2d(3, 8, 3, stride=4, padding=1)
    side = fa.side_branches.create("module", module=net, channels=8, stride=4)
    assert side.feature_info == [FeatureInfo(8, 4)]
    assert not net.weight.requires_grad and not side.training
    images = torch.randn(1, 3, 32, 32)
    assert torch.equal(side(images), net(images))  # mean/std default to the tracker's: no renormalisation
    wrong = fa.side_branches.create("module", module=net, channels=16, stride=4)
    with pytest.raises(RuntimeError, match="8 channels|16 channels"):
        wrong(images)

    class TwoMaps(nn.Module):
        def forward(self, x):
            return [x[:, :1, ::2, ::2], x[:, :2, ::4, ::4]]

    double = fa.side_branches.create("module", module=TwoMaps(), channels=[1, 2], stride=[2, 4])
    maps = double(images)
    assert [m.shape[1] for m in maps] == [1, 2] and side_dims(double) == (1, 2)


def test_several_branches_feed_one_adapter(tmp_path, weight) -> None:
    path = tmp_path / "depth.onnx"
    _conv_model(path, weight, in_shape=["N", "H", "W"])
    branches = [
        fa.side_branches.create("trans2seg_tiny"),
        fa.side_branches.create("onnx", path=path),
        fa.side_branches.create("module", module=nn.Conv2d(3, 8, 1, stride=8), channels=8, stride=8),
    ]
    dims = side_dims(branches)
    assert dims == (128, 4, 8)
    adapter = fa.FeatureFusionAdapter(main_dim=16, side_dims=dims, d_model=32, num_layers=1, nhead=4, dim_feedforward=64)
    assert adapter.config.num_tokens == 5
    images = torch.randn(2, 3, 64, 64)
    sides = run_sides(branches, images)
    assert [tuple(s.shape) for s in sides] == [(2, 128, 4, 4), (2, 4, 32, 32), (2, 8, 8, 8)]

    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.backbone = nn.Conv2d(3, 16, 16, stride=16)
            self.head = nn.Conv2d(16, 16, 1)

        def forward(self, images):
            return self.head(self.backbone(images))

    net = Net().eval()
    fused = fa.attach(net, adapter.eval(), branches, spec=fa.HookSpec("backbone", "backbone"))
    with torch.no_grad():
        out = fused(images)
        main = net.backbone.forward(images)
        assert torch.allclose(out, net.head(adapter(main, sides)), atol=1e-5)
    fused.detach()
