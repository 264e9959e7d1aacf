"""Precise RoI Pooling (Jiang et al., ECCV 2018) in pure, vectorised PyTorch, exact in value and gradient.

The ATOM and DiMP tracker families pool their box features with it (pytracking's ``PrRoIPool2D``). The feature map
is read as a function on the plane: ``F[b, c, i, j]`` sits at the integer point ``(y=i, x=j)`` (no half-pixel
offset), is extended by zeros outside the map and interpolated bilinearly in between, so it ramps linearly to 0 over
the one-cell band around the map and is exactly 0 beyond. A roi row is ``[batch_index, x1, y1, x2, y2]`` in image
coordinates; scaled by ``spatial_scale`` it is cut into ``pooled_height x pooled_width`` equal bins, and each output
is the exact integral of the interpolant over its bin divided by the bin's area. A bin of zero area (zero-size or
inverted roi) gives 0 and passes zero gradient.

The interpolant is separable, ``sum_ij F[i, j] hat(y - i) hat(x - j)`` with ``hat(t) = max(0, 1 - |t|)``, so a bin's
integral is ``Wy @ F @ Wx^T`` where ``Wx[pw, j]`` is the integral of ``hat(x - j)`` over the bin's x-range (a
piecewise-quadratic closed form in the bounds) and ``Wy`` likewise. Autograd through these closed forms gives the
exact gradients with respect to the features (the weights) and the roi coordinates (the edge line integrals); the
batch-index column gets gradient 0. Rois are processed grouped by image, so ``F[b_k]`` is never gathered per roi.
"""

from __future__ import annotations

import torch
from torch import nn

from ..errors import FusionAdapterError

__all__ = ["PrRoIPool2D", "prroi_pool2d"]

# Largest (rois x bins x C x map side) intermediate one matmul materialises (elements); larger groups are chunked.
_MAX_INTERMEDIATE = 1 << 24


def _hat_integral(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Exact integral of hat(t) = max(0, 1 - |t|) over [lo, hi] (lo <= hi), well conditioned for narrow ranges.

    Split at the kink: on [-1, 0] hat is 1 + t, on [0, 1] it is 1 - t; each piece is (width) * (mean of the line).
    The left piece passes no gradient at t >= 0 so the derivative at the kink (hat(0) = 1) is not counted twice.
    """
    zero = lo.new_zeros(())
    lo_l = torch.where(lo < 0, lo.clamp(min=-1.0), zero)
    hi_l = torch.where(hi < 0, hi.clamp(min=-1.0), zero)
    lo_r = lo.clamp(0.0, 1.0)
    hi_r = hi.clamp(0.0, 1.0)
    left = (hi_l - lo_l) * (1.0 + 0.5 * (lo_l + hi_l))
    right = (hi_r - lo_r) * (1.0 - 0.5 * (lo_r + hi_r))
    return left + right


def _axis_weights(start: torch.Tensor, end: torch.Tensor, bins: int, size: int) -> torch.Tensor:
    """(K, bins, size) weights: integral of hat(s - j) over each bin of [start, end], divided by the bin length.

    Bins of non-positive length get all-zero weights (and so zero output and zero gradient, never NaN).
    """
    extent = (end - start).clamp(min=0.0)
    bin_len = extent / bins
    steps = torch.arange(bins, device=start.device, dtype=start.dtype)
    lo = start[:, None] + steps * bin_len[:, None]  # (K, bins)
    hi = lo + bin_len[:, None]
    grid = torch.arange(size, device=start.device, dtype=start.dtype)
    integral = _hat_integral(lo[:, :, None] - grid, hi[:, :, None] - grid)  # (K, bins, size)
    valid = bin_len > 0
    safe_len = torch.where(valid, bin_len, torch.ones_like(bin_len))
    weights = integral / safe_len[:, None, None]
    return torch.where(valid[:, None, None], weights, torch.zeros_like(weights))


def _pool_group(
    feat: torch.Tensor, w_first: torch.Tensor, w_second: torch.Tensor, max_intermediate: int
) -> torch.Tensor:
    """out[n, c, q, p] = sum_{a, l} w_second[n, q, a] feat[c, a, l] w_first[n, p, l] for one image's rois.

    ``feat`` is (C, A, L); the L axis is contracted first with one matmul over all rois of the chunk, then A with a
    batched matmul per roi. Returns (n, C, Q, P).
    """
    channels, size_a, size_l = feat.shape
    n, bins_first, _ = w_first.shape
    bins_second = w_second.shape[1]
    flat = feat.reshape(channels * size_a, size_l)
    chunk = max(1, max_intermediate // max(1, bins_first * channels * size_a))
    outs = []
    for begin in range(0, n, chunk):
        wf = w_first[begin : begin + chunk]
        ws = w_second[begin : begin + chunk]
        m = wf.shape[0]
        inter = wf.reshape(m * bins_first, size_l) @ flat.t()  # (m*P, C*A)
        res = torch.bmm(inter.view(m, bins_first * channels, size_a), ws.transpose(1, 2))  # (m, P*C, Q)
        outs.append(res.view(m, bins_first, channels, bins_second).permute(0, 2, 3, 1))
    return outs[0] if len(outs) == 1 else torch.cat(outs, dim=0)


def _check_inputs(features: torch.Tensor, rois: torch.Tensor, pooled_height: int, pooled_width: int) -> None:
    if not isinstance(features, torch.Tensor) or features.dim() != 4:
        shape = tuple(features.shape) if isinstance(features, torch.Tensor) else type(features).__name__
        raise FusionAdapterError(f"prroi_pool2d: features must be a 4-D tensor (B, C, H, W), got {shape}")
    if not isinstance(rois, torch.Tensor) or rois.dim() != 2 or rois.shape[1] != 5:
        shape = tuple(rois.shape) if isinstance(rois, torch.Tensor) else type(rois).__name__
        raise FusionAdapterError(
            f"prroi_pool2d: rois must be a (K, 5) tensor of [batch_index, x1, y1, x2, y2], got {shape}"
        )
    if not features.is_floating_point() or not rois.is_floating_point():
        raise FusionAdapterError(
            f"prroi_pool2d: features and rois must be floating point, got {features.dtype} and {rois.dtype}"
        )
    if features.device != rois.device:
        raise FusionAdapterError(f"prroi_pool2d: features on {features.device} but rois on {rois.device}")
    for name, value in (("pooled_height", pooled_height), ("pooled_width", pooled_width)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise FusionAdapterError(f"prroi_pool2d: {name} must be a positive int, got {value!r}")


def prroi_pool2d(
    features: torch.Tensor, rois: torch.Tensor, pooled_height: int, pooled_width: int, spatial_scale: float
) -> torch.Tensor:
    """Precise RoI Pooling of ``features`` (B, C, H, W) over ``rois`` (K, 5) into (K, C, pooled_height, pooled_width).

    Each output is the exact mean of the bilinearly interpolated (zero-extended) map over its bin; differentiable
    exactly in both the features and the roi coordinates.
    """
    _check_inputs(features, rois, pooled_height, pooled_width)
    batch, channels, height, width = features.shape
    num_rois = rois.shape[0]
    # Geometry in at least float32 (bf16/half inputs would lose the bin borders); matmuls in the features' dtype.
    geo_dtype = torch.promote_types(torch.promote_types(features.dtype, rois.dtype), torch.float32)
    coords = rois[:, 1:].to(geo_dtype) * spatial_scale
    x1, y1, x2, y2 = coords.unbind(dim=1)
    if num_rois == 0:
        empty = features.new_zeros((0, channels, pooled_height, pooled_width))
        # Keep the (empty) result attached to the graph so a backward pass still runs (and gives zero gradients).
        return empty + 0 * (features.sum() + coords.sum().to(features.dtype))

    batch_index = rois[:, 0].detach()
    if not bool(torch.isfinite(batch_index).all()):
        raise FusionAdapterError("prroi_pool2d: rois batch_index column (column 0) contains a non-finite value")
    batch_index = batch_index.long()  # truncation toward zero, as the reference kernel does
    low, high = int(batch_index.min()), int(batch_index.max())
    if low < 0 or high >= batch:
        bad = low if low < 0 else high
        raise FusionAdapterError(
            f"prroi_pool2d: rois batch_index {bad} out of range for features with batch size {batch}"
        )

    wx = _axis_weights(x1, x2, pooled_width, width).to(features.dtype)  # (K, PW, W)
    wy = _axis_weights(y1, y2, pooled_height, height).to(features.dtype)  # (K, PH, H)

    # Contract first the axis that gives the smaller intermediate (rois x bins x C x other side).
    x_first = pooled_width * height <= pooled_height * width
    feats = features if x_first else features.transpose(2, 3)

    if low == high:
        groups = [(low, None)]
    else:
        order = torch.argsort(batch_index, stable=True)
        counts = torch.bincount(batch_index, minlength=batch).tolist()
        groups, begin = [], 0
        for b, count in enumerate(counts):
            if count:
                groups.append((b, order[begin : begin + count]))
                begin += count

    outs = []
    for b, idx in groups:
        gx = wx if idx is None else wx.index_select(0, idx)
        gy = wy if idx is None else wy.index_select(0, idx)
        if x_first:
            outs.append(_pool_group(feats[b], gx, gy, _MAX_INTERMEDIATE))  # (n, C, PH, PW)
        else:
            outs.append(_pool_group(feats[b], gy, gx, _MAX_INTERMEDIATE).transpose(2, 3))
    if len(groups) == 1:
        return outs[0].contiguous()
    out_sorted = torch.cat(outs, dim=0)
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(num_rois, device=order.device)
    return out_sorted.index_select(0, inverse)


class PrRoIPool2D(nn.Module):
    """Precise RoI Pooling layer with pytracking's constructor ``(pooled_height, pooled_width, spatial_scale)``.

    ``forward(features (B, C, H, W), rois (K, 5) [batch_index, x1, y1, x2, y2])`` returns
    (K, C, pooled_height, pooled_width).
    """

    def __init__(self, pooled_height: int, pooled_width: int, spatial_scale: float) -> None:
        super().__init__()
        self.pooled_height = pooled_height
        self.pooled_width = pooled_width
        self.spatial_scale = spatial_scale

    def forward(self, features: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
        return prroi_pool2d(features, rois, self.pooled_height, self.pooled_width, self.spatial_scale)

    def extra_repr(self) -> str:
        sizes = f"pooled_height={self.pooled_height}, pooled_width={self.pooled_width}"
        return f"{sizes}, spatial_scale={self.spatial_scale:g}"
