"""Sine position encodings of feature-map grids (the 'lin_sine' variant ToMP uses)."""

from __future__ import annotations

import math

import torch
from torch import nn

from ..errors import FusionAdapterError


class LinearSinePositionEncoding(nn.Module):
    """Encode each cell's normalised (x, y) centre with sines and cosines of linearly spaced frequencies.

    Cell k of an n-cell axis sits at ``(k + 0.5) / n``; frequency i (1..depth) is ``i * pi * factor``
    with ``factor = max_spatial_resolution / depth`` (anti-aliasing: the highest frequency still fits
    the finest grid) or 1 without it. Channels are ``[sin(f1 x), sin(f1 y), ..., sin(fD x), sin(fD y),
    cos(f1 x), cos(f1 y), ...]``, ``4 * depth == num_pos_feats * 2`` in all, so ``num_pos_feats =
    d_model // 2`` gives ``d_model`` channels. It has no parameters (nothing in the state dict).
    """

    def __init__(self, num_pos_feats: int, max_spatial_resolution: int | None = None) -> None:
        super().__init__()
        if num_pos_feats < 2 or num_pos_feats % 2:
            raise FusionAdapterError(f"num_pos_feats must be an even number >= 2, got {num_pos_feats}")
        self.depth = num_pos_feats // 2
        self.num_channels = 2 * num_pos_feats
        if max_spatial_resolution is not None and max_spatial_resolution <= 0:
            raise FusionAdapterError(f"max_spatial_resolution must be positive, got {max_spatial_resolution}")
        self.factor = 1.0 if max_spatial_resolution is None else max_spatial_resolution / self.depth
        self.max_spatial_resolution = max_spatial_resolution

    @torch.no_grad()
    def forward(self, height: int, width: int, device: torch.device | None = None) -> torch.Tensor:
        """The (num_channels, height, width) encoding of a height x width grid."""
        eps = 1e-6  # the reference implementation divides by (n + 1e-6); kept for bitwise-close parity
        ys = (torch.arange(1, height + 1, dtype=torch.float32, device=device) - 0.5) / (height + eps)
        xs = (torch.arange(1, width + 1, dtype=torch.float32, device=device) - 0.5) / (width + eps)
        grid = torch.stack(
            [xs.view(1, width).expand(height, width), ys.view(height, 1).expand(height, width)], dim=-1
        )  # (H, W, 2): x then y
        freqs = [i * self.factor * math.pi for i in range(1, self.depth + 1)]
        angles = torch.stack([f * grid for f in freqs], dim=2).flatten(2)  # (H, W, depth*2)
        return torch.cat([angles.sin(), angles.cos()], dim=-1).permute(2, 0, 1).contiguous()

    def extra_repr(self) -> str:
        return f"channels={self.num_channels}, max_spatial_resolution={self.max_spatial_resolution}"
