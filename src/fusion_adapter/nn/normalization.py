"""Normalisation layers of the pytracking feature spaces."""

from __future__ import annotations

import math

import torch
from torch import nn


class InstanceL2Norm(nn.Module):
    """Scale each sample's whole (C,H,W) map to L2 norm ``scale * sqrt(C*H*W)`` (pytracking's layer).

    ToMP and DiMP end their head feature extractors with it (scale ``sqrt(1/(C*k*k))``), so an adapter
    that writes into their feature space ends with the same layer. With ``size_average=False`` the
    target norm is ``scale`` alone.
    """

    def __init__(self, size_average: bool = True, eps: float = 1e-5, scale: float = 1.0) -> None:
        super().__init__()
        self.size_average = size_average
        self.eps = eps
        self.scale = scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        squared_norm = (x * x).reshape(x.shape[0], 1, 1, -1).sum(dim=3, keepdim=True)
        if self.size_average:
            numel = x.shape[1] * x.shape[2] * x.shape[3]
            return x * (self.scale * (numel / (squared_norm + self.eps)).sqrt())
        return x * (self.scale / (squared_norm + self.eps).sqrt())

    def extra_repr(self) -> str:
        return f"scale={self.scale:.6g}, eps={self.eps:g}, size_average={self.size_average}"


def head_feature_scale(channels: int, filter_size: int = 1) -> float:
    """The InstanceL2Norm scale pytracking uses for a head feature space: sqrt(1 / (C * k * k))."""
    return math.sqrt(1.0 / (channels * filter_size * filter_size))
