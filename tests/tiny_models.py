"""Tiny models with pytracking's module layout and call pattern, shared by the core tests."""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn

import fusion_adapter as fa
from fusion_adapter.nn import InstanceL2Norm


class TinyBackbone(nn.Module):
    """Images (B,3,32,32) -> OrderedDict(layer2, layer3) like pytracking's ResNet feature extractor."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 8, 3, stride=2, padding=1)
        self.bn1 = nn.BatchNorm2d(8)
        self.layer2 = nn.Conv2d(8, 12, 3, stride=2, padding=1)
        self.layer3 = nn.Conv2d(12, 16, 3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> OrderedDict:
        x = torch.relu(self.bn1(self.conv1(x)))
        l2 = torch.relu(self.layer2(x))
        return OrderedDict(layer2=l2, layer3=torch.relu(self.layer3(l2)))


class TinyHead(nn.Module):
    def __init__(self, dim: int = 8) -> None:
        super().__init__()
        self.feature_extractor = nn.Sequential(nn.Conv2d(16, dim, 3, padding=1, bias=False), InstanceL2Norm(scale=dim**-0.5))
        self.classifier = nn.Conv2d(dim, 1, 1)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.classifier(self.feature_extractor(feat))


class TinyTracker(nn.Module):
    """A ToMP-shaped network: ``feature_extractor`` (images) -> ``head.feature_extractor`` (fused)."""

    def __init__(self, dim: int = 8) -> None:
        super().__init__()
        self.feature_extractor = TinyBackbone()
        self.head = TinyHead(dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.head(self.feature_extractor(images)["layer3"])


class TinySide(nn.Module):
    """A side branch: images -> (B,6,8,8), a different grid than the main 4x4 features."""

    def __init__(self, channels: int = 6) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, channels, 3, stride=4, padding=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.conv(images))


TINY_SPEC = fa.HookSpec(image_module="feature_extractor", feature_module="head.feature_extractor")


def tiny_adapter(main_dim: int = 8, side_dims: tuple[int, ...] = (6,), **kwargs) -> fa.FeatureFusionAdapter:
    options = dict(d_model=16, num_layers=2, nhead=2, dim_feedforward=32, projection_dim=32)
    options.update(kwargs)
    return fa.FeatureFusionAdapter(main_dim=main_dim, side_dims=side_dims, **options)
