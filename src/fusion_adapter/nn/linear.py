"""``linear``: a linear layer (then ReLU or a residual add) on oneDNN's fused kernels where they are faster.

Shared by the adapter and the trackers' transformer heads: on a CPU in bf16 without autograd, oneDNN's
``_linear_pointwise`` runs the matrix multiply with the bias, ReLU or residual add fused into it; everywhere
else it is ``F.linear`` followed by an in-place ReLU or add, which computes the same values as the
out-of-place ops.

The fused kernel exists only where oneDNN can build a bf16 inner product: CPUs with AVX512-BF16 or AMX
(``torch.ops.mkldnn._is_mkldnn_bf16_supported()``), and not under an ``ONEDNN_MAX_CPU_ISA`` cap below them.
:func:`fused_bf16_available` checks both once per process (the report, then one tiny call); on any other
x86-64 CPU (AVX2 without AVX-512, for example) every call takes the portable path.
"""

from __future__ import annotations

import functools
import logging

import torch
import torch.nn.functional as F

logger = logging.getLogger("fusion_adapter")


@functools.cache
def fused_bf16_available() -> bool:
    """Whether oneDNN's fused bf16 linear runs on this CPU: torch reports bf16 support and a tiny call succeeds.

    The report reads the CPU's flags; the call also catches an ``ONEDNN_MAX_CPU_ISA`` cap (or a build without
    the op), under which oneDNN cannot create the primitive although the CPU could run it.
    """
    try:
        if not (torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()):
            return False
        probe = torch.ones(1, 8, dtype=torch.bfloat16)
        torch.ops.mkldnn._linear_pointwise(probe, torch.ones(8, 8, dtype=torch.bfloat16), None, "none", [], "")
    except (AttributeError, RuntimeError) as exc:
        logger.debug("oneDNN's fused bf16 linear is unavailable (%s); using F.linear", exc)
        return False
    return True


def linear(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    relu: bool = False,
    residual: torch.Tensor | None = None,
) -> torch.Tensor:
    """``x @ weight.T + bias``, then ReLU or ``+ residual``: oneDNN's fused kernels for CPU bf16 without
    autograd where this CPU has them (:func:`fused_bf16_available`), else addmm (and in-place ReLU / add).

    In bf16 the fused kernels are 10-20% faster than addmm and make the ReLU and the residual add free,
    where a separate bf16 ReLU costs as much as the matrix multiply before it (docs/benchmarks.md).
    """
    if weight.dtype == torch.bfloat16 and x.dtype == torch.float32 and torch.is_autocast_enabled(x.device.type):
        x = x.to(torch.bfloat16)  # what autocast would do inside F.linear, done here so the fused kernel can run
    if (
        x.dtype == torch.bfloat16
        and weight.dtype == torch.bfloat16
        and x.device.type == "cpu"
        and not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad))
        and fused_bf16_available()
    ):
        pointwise = torch.ops.mkldnn._linear_pointwise
        if residual is not None and residual.dtype == torch.bfloat16:
            return pointwise.binary(x, residual.contiguous(), weight, bias, "add")
        if residual is None:
            return pointwise(x, weight, bias, "relu" if relu else "none", [], "")
    out = F.linear(x, weight, bias)
    if relu:
        out = F.relu(out, inplace=True)
    return out if residual is None else out.add_(residual)
