"""The fused feature path (backbone -> head feature module -> adapter) as one exported module, and the CLI."""

from __future__ import annotations

import math
from dataclasses import replace

import onnx
import pytest
import torch
from torch import nn

import fusion_adapter as fa
from fusion_adapter.export import FusedFeaturePath, export_fused_path_onnx, onnx_session, run_onnx
from fusion_adapter.nn import InstanceL2Norm, resnet18
from fusion_adapter.side.trans2seg import TINY, Trans2SegBranch


class ToyTracker(nn.Module):
    """ToMP-shaped: a ResNet ``feature_extractor`` (dict output) and ``head.feature_extractor`` on layer3."""

    def __init__(self) -> None:
        super().__init__()
        self.feature_extractor = resnet18(base_width=8, layers=(1, 1, 1, 1), output_layers=("layer3",), num_classes=None)
        self.head = nn.Module()
        self.head.feature_extractor = nn.Sequential(
            nn.Conv2d(32, 16, 3, padding=1, bias=False), InstanceL2Norm(scale=math.sqrt(1 / 16))
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.head.feature_extractor(self.feature_extractor(images)["layer3"])


SPEC = fa.HookSpec("feature_extractor", "head.feature_extractor")


def _adapter(side_dims) -> fa.FeatureFusionAdapter:
    return fa.FeatureFusionAdapter(16, side_dims, d_model=32, num_layers=2, nhead=4, dim_feedforward=64, projection_dim=48)


def test_fused_path_equals_the_hooked_model_and_exports_without_hooks(tmp_path) -> None:
    torch.manual_seed(0)
    net = ToyTracker().eval()
    side = Trans2SegBranch(replace(TINY, embed_dim=32, depth=1, num_heads=4))
    adapter = _adapter((32,)).eval()
    fused = fa.attach(net, adapter, side, spec=SPEC)
    images = torch.randn(2, 3, 64, 64)
    path_module = FusedFeaturePath.from_fused(fused).eval()
    with torch.no_grad():
        hooked = fused(images)
        calls = fused.hooks.calls()
        direct = path_module(images)
        assert fused.hooks.calls() == calls  # the explicit path never runs the hooks
        with fused.disabled():
            assert torch.equal(path_module.main_features(images), net(images))
    assert torch.allclose(direct, hooked, atol=1e-6)

    out = export_fused_path_onnx(path_module, tmp_path / "fused.onnx", image_size=(64, 64), batch=2, check=False)
    model = onnx.load(str(out))
    assert [i.name for i in model.graph.input] == ["images"] and [o.name for o in model.graph.output] == ["fused"]
    batch3 = torch.randn(3, 3, 64, 64)
    with torch.no_grad():
        expected = path_module(batch3)
    assert torch.allclose(run_onnx(onnx_session(out), [batch3]), expected, atol=1e-4, rtol=0)
    fused.detach()


def test_fused_path_names_bad_module_paths() -> None:
    with pytest.raises(AttributeError, match="'head.missing' is not a submodule"):
        FusedFeaturePath(ToyTracker(), _adapter((4,)), fa.HookSpec("feature_extractor", "head.missing"))
    with pytest.raises(ValueError, match=r"side branches give channels \(128,\)"):
        FusedFeaturePath(ToyTracker(), _adapter((4,)), SPEC, sides=[Trans2SegBranch(TINY)])


def test_fused_path_of_a_registered_binding_matches_its_hooks() -> None:
    torch.manual_seed(3)
    net = fa.trackers.create("tomp_tiny")
    dim = fa.trackers.get("tomp_tiny").feature_dim
    side = fa.side_branches.create("module", module=nn.Conv2d(3, 8, 16, stride=16), channels=8, stride=16)
    adapter = fa.FeatureFusionAdapter(dim, (8,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64).eval()
    fused = fa.attach(net, adapter, side, tracker="tomp_tiny")
    images = torch.randn(2, 3, 160, 160)
    with torch.no_grad():
        hooked = net.head.extract_head_feat(net.get_backbone_head_feat(net.extract_backbone_features(images)))
        direct = FusedFeaturePath.from_fused(fused)(images)
    assert torch.allclose(direct, hooked, atol=1e-6)
    fused.detach()
