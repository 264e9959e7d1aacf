"""IoU-Net training proposals shared by the families that train an ``AtomIoUNet`` (ATOM, DiMP).

pytracking's ``perturb_box`` as tensors: each proposal perturbs a target box's centre and size with Gaussian noise
of standard deviation ``sigma * sqrt(w * h)``, ``sigma`` drawn uniformly from the sigma factors (pytracking's
(0.01, 0.05, 0.1, 0.2, 0.3)); a width or height at or below one pixel becomes 15-50 % of the target's; boxes are
rounded to whole pixels; a proposal whose IoU with the box is not above ``min_iou`` (0.1) is drawn again with 0.9
times the spread (up to 100 times). IoUs are of continuous boxes (corners x, x + w).

Sampling is reproducible: :func:`batch_seed` derives a seed from a batch's boxes and ``meta`` (and a per-family
namespace), so the same batch gets the same proposals in any process and a resumed training run stays
bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from ...errors import FusionAdapterError

__all__ = [
    "PROPOSAL_MIN_IOU",
    "PROPOSAL_SIGMA_FACTORS",
    "batch_seed",
    "best_proposal_iou",
    "box_iou",
    "sample_proposals",
]

PROPOSAL_MIN_IOU = 0.1
PROPOSAL_SIGMA_FACTORS = (0.01, 0.05, 0.1, 0.2, 0.3)
_PROPOSAL_TRIES = 100


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of continuous boxes (..., 4) as x, y, w, h (corners x and x + w), broadcasting; 0 for empty unions."""
    x1 = torch.maximum(a[..., 0], b[..., 0])
    y1 = torch.maximum(a[..., 1], b[..., 1])
    x2 = torch.minimum(a[..., 0] + a[..., 2], b[..., 0] + b[..., 2])
    y2 = torch.minimum(a[..., 1] + a[..., 3], b[..., 1] + b[..., 3])
    inter = (x2 - x1).clamp(min=0) * (y2 - y1).clamp(min=0)
    union = a[..., 2] * a[..., 3] + b[..., 2] * b[..., 3] - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(inter))


def _perturb(boxes: torch.Tensor, spread: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """One jittered, pixel-rounded candidate per box (M, 4) with per-box noise scale ``spread`` (M,)."""
    noise = torch.randn(boxes.shape[0], 4, generator=generator, dtype=boxes.dtype) * spread.unsqueeze(1)
    fallback = 0.15 + 0.35 * torch.rand(boxes.shape[0], 4, generator=generator, dtype=boxes.dtype)
    w, h = boxes[:, 2], boxes[:, 3]
    cx = boxes[:, 0] + 0.5 * w + noise[:, 0]
    cy = boxes[:, 1] + 0.5 * h + noise[:, 1]
    new_w = w + noise[:, 2]
    new_h = h + noise[:, 3]
    new_w = torch.where(new_w <= 1, w * fallback[:, 0], new_w)
    new_h = torch.where(new_h <= 1, h * fallback[:, 1], new_h)
    out = torch.stack((cx - 0.5 * new_w, cy - 0.5 * new_h, new_w, new_h), dim=1).round()
    out[:, 2] = torch.where(out[:, 2] <= 1, w * fallback[:, 2], out[:, 2])
    out[:, 3] = torch.where(out[:, 3] <= 1, h * fallback[:, 3], out[:, 3])
    return out


def sample_proposals(
    boxes: torch.Tensor,
    generator: torch.Generator,
    num_proposals: int,
    min_iou: float = PROPOSAL_MIN_IOU,
    sigma_factors: Sequence[float] = PROPOSAL_SIGMA_FACTORS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Jittered proposals (..., P, 4) around boxes (..., 4) and their IoUs (..., P) with the box, in [0, 1].

    Sampled on the CPU with ``generator`` (a CPU ``torch.Generator``) in float32, returned on the boxes' device and
    dtype; see the module docstring for the distribution.
    """
    if boxes.shape[-1] != 4 or num_proposals < 1 or not sigma_factors:
        raise FusionAdapterError(
            f"sample_proposals needs boxes (..., 4), num_proposals >= 1 and sigma factors; got {tuple(boxes.shape)}, "
            f"{num_proposals}, {tuple(sigma_factors)}"
        )
    lead = boxes.shape[:-1]
    target = boxes.detach().to("cpu", torch.float32).reshape(-1, 1, 4).expand(-1, num_proposals, 4).reshape(-1, 4)
    count = target.shape[0]
    factors = torch.tensor(tuple(sigma_factors), dtype=torch.float32)
    sigma = factors[torch.randint(len(factors), (count,), generator=generator)]
    spread = (target[:, 2] * target[:, 3]).clamp(min=0).sqrt() * sigma
    proposals = target.clone()
    ious = torch.zeros(count)
    pending = torch.arange(count)
    for _ in range(_PROPOSAL_TRIES):
        candidates = _perturb(target[pending], spread[pending], generator)
        candidate_iou = box_iou(target[pending], candidates)
        proposals[pending] = candidates
        ious[pending] = candidate_iou
        rejected = candidate_iou <= min_iou
        pending = pending[rejected]
        if pending.numel() == 0:
            break
        spread[pending] *= 0.9
    proposals = proposals.reshape(*lead, num_proposals, 4).to(device=boxes.device, dtype=boxes.dtype)
    return proposals, ious.reshape(*lead, num_proposals).to(device=boxes.device, dtype=boxes.dtype)


def batch_seed(batch: Mapping[str, Any], namespace: str) -> int:
    """A 63-bit seed from the batch's train/test boxes (their float32 bytes), its ``meta`` and ``namespace`` (the
    family, e.g. 'dimp'): equal batches, equal seeds, in every process and on every device."""
    digest = hashlib.blake2b(f"fusion_adapter.{namespace}.proposals.v1".encode(), digest_size=8)
    for key in ("train_boxes", "test_boxes"):
        boxes = batch[key].detach().to("cpu", torch.float32).contiguous()
        digest.update(repr(tuple(boxes.shape)).encode())
        digest.update(boxes.numpy().tobytes())
    meta = batch.get("meta")
    if meta:
        digest.update(json.dumps(meta, sort_keys=True, default=str).encode())
    return int.from_bytes(digest.digest(), "little") & ((1 << 63) - 1)


def best_proposal_iou(iou_pred: torch.Tensor, proposal_iou: torch.Tensor) -> torch.Tensor:
    """The true IoU of the proposal the IoU-Net ranks highest in each frame (..., P), averaged: how good a box it
    would pick."""
    best = iou_pred.detach().argmax(dim=-1, keepdim=True)
    return proposal_iou.gather(-1, best).mean()
