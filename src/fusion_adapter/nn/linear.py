"""``linear``: a linear layer (then ReLU or a residual add) on oneDNN's fused kernels where they are faster.

Shared by the adapter and the trackers' transformer heads: on a CPU in bf16 without autograd, oneDNN's
``_linear_pointwise`` runs the matrix multiply with the bias, ReLU or residual add fused into it; everywhere
else it is ``F.linear`` followed by an in-place ReLU or add, which computes the same values as the
out-of-place ops.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

try:  # oneDNN's linear with fused post-ops (CPU builds with MKLDNN)
    _LINEAR_POINTWISE = torch.ops.mkldnn._linear_pointwise if torch.backends.mkldnn.is_available() else None
except (AttributeError, RuntimeError):  # pragma: no cover (a build without the op)
    _LINEAR_POINTWISE = None


def linear(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    relu: bool = False,
    residual: torch.Tensor | None = None,
) -> torch.Tensor:
    """``x @ weight.T + bias``, then ReLU or ``+ residual``: oneDNN's fused kernels for CPU bf16 without
    autograd, else addmm (and in-place ReLU / add).

    In bf16 the fused kernels are 10-20% faster than addmm and make the ReLU and the residual add free,
    where a separate bf16 ReLU costs as much as the matrix multiply before it (docs/benchmarks.md).
    """
    if weight.dtype == torch.bfloat16 and x.dtype == torch.float32 and torch.is_autocast_enabled(x.device.type):
        x = x.to(torch.bfloat16)  # what autocast would do inside F.linear, done here so the fused kernel can run
    if (
        _LINEAR_POINTWISE is not None
        and x.dtype == torch.bfloat16
        and weight.dtype == torch.bfloat16
        and x.device.type == "cpu"
        and not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad))
    ):
        if residual is not None and residual.dtype == torch.bfloat16:
            return _LINEAR_POINTWISE.binary(x, residual.contiguous(), weight, bias, "add")
        if residual is None:
            return _LINEAR_POINTWISE(x, weight, bias, "relu" if relu else "none", [], "")
    out = F.linear(x, weight, bias)
    if relu:
        out = F.relu(out, inplace=True)
    return out if residual is None else out.add_(residual)
