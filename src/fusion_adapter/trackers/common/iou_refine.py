"""IoU-Net box refinement shared by DiMP and ATOM: gradient ascent of predicted IoU over jittered proposals.

From the current estimate (a box x, y, w, h in crop pixels) :func:`initial_proposals` draws
``num_init_random_boxes`` random boxes around it: the centre moves uniformly by up to ``box_jitter_pos / 2`` and
the size by up to ``box_jitter_sz / 2`` of the box's square size ``sqrt(w h)`` (sizes kept >= a third of the
shorter side); the estimate itself comes first. :func:`optimize_boxes` then takes ``box_refinement_iter`` gradient
ascent steps on the predicted IoU, in one of two parametrisations (pytracking's ``box_refinement_space``):

- ``'default'`` (ATOM, DiMP-50/18): ``box += step * dIoU/dbox * (w, h, w, h)``, i.e. steps relative to the size;
- ``'relative'`` (PrDiMP, super-DiMP): optimise ``(cx / w0, cy / h0, log w, log h)`` with (w0, h0) the estimate's
  size, ``rel += step * dIoU/drel``.

``box_refinement_step_length`` is one number or a pair (position, size); it is multiplied by
``box_refinement_step_decay`` after every step. :func:`select_box` drops boxes whose aspect ratio exceeds
``maximal_aspect_ratio`` (either way) and averages the ``iounet_k`` boxes with the highest predicted IoU.

The IoU predictor is any callable ``proposals (1, P, 4) -> IoUs (1, P)`` differentiable in the proposals, such as
:func:`iounet_predictor` over AtomIoUNet's ``predict_iou(modulation, feat, proposals)``. Gradients are taken with
``torch.enable_grad()`` locally (trackers otherwise run under ``no_grad``) and with respect to the proposals only,
so no parameter ``.grad`` is ever written; ``torch.inference_mode()`` forbids this and is refused. The target's
modulation vectors come from the first frame (:func:`iounet_modulation`) and are kept for the whole sequence.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import torch

from ...errors import FusionAdapterError, StateError

__all__ = [
    "BoxRefinementParams",
    "IoUPredictor",
    "RefinedBox",
    "initial_proposals",
    "iounet_modulation",
    "iounet_predictor",
    "optimize_boxes",
    "refine_box",
    "select_box",
]

IoUPredictor = Callable[[torch.Tensor], torch.Tensor]
BOX_REFINEMENT_SPACES = ("default", "relative")


@dataclass(frozen=True)
class BoxRefinementParams:
    """Settings of the refinement (defaults = pytracking's ATOM and DiMP-50 parameter files)."""

    num_init_random_boxes: int = 9
    box_jitter_pos: float = 0.1
    box_jitter_sz: float = 0.5
    maximal_aspect_ratio: float = 6.0
    box_refinement_iter: int = 5
    box_refinement_step_length: float | tuple[float, float] = 1.0
    box_refinement_step_decay: float = 1.0
    box_refinement_space: str = "default"
    iounet_k: int = 3

    @classmethod
    def of(cls, settings: object) -> BoxRefinementParams:
        """The refinement settings a tracker's flat parameter object holds under these names (pytracking's)."""
        return cls(**{f.name: getattr(settings, f.name) for f in fields(cls)})

    def __post_init__(self) -> None:
        if self.box_refinement_space not in BOX_REFINEMENT_SPACES:
            raise FusionAdapterError(
                f"box_refinement_space must be one of {BOX_REFINEMENT_SPACES}, got {self.box_refinement_space!r}"
            )
        if self.num_init_random_boxes < 0 or self.box_refinement_iter < 0 or self.iounet_k < 1:
            raise FusionAdapterError("need num_init_random_boxes >= 0, box_refinement_iter >= 0 and iounet_k >= 1")
        if self.maximal_aspect_ratio <= 1:
            raise FusionAdapterError(f"maximal_aspect_ratio must be > 1, got {self.maximal_aspect_ratio}")
        step = self.box_refinement_step_length
        if not isinstance(step, (int, float)):
            step = tuple(float(s) for s in step)
            if len(step) != 2:
                raise FusionAdapterError(f"box_refinement_step_length must be a number or a (position, size) pair, "
                                         f"got {self.box_refinement_step_length!r}")
            object.__setattr__(self, "box_refinement_step_length", step)


@dataclass(frozen=True)
class RefinedBox:
    """The refined box x, y, w, h (float64, CPU) and the mean predicted IoU of the boxes averaged into it."""

    box: torch.Tensor
    iou: float


def iounet_predictor(iou_net: torch.nn.Module, modulation: Sequence[torch.Tensor],
                     iou_feat: Sequence[torch.Tensor]) -> IoUPredictor:
    """IoU predictor of an AtomIoUNet-like module for one test frame's IoU features and a target's modulation."""

    def predict(proposals: torch.Tensor) -> torch.Tensor:
        return iou_net.predict_iou(modulation, iou_feat, proposals)

    return predict


def iounet_modulation(iou_net: torch.nn.Module, feat: Sequence[torch.Tensor], boxes: torch.Tensor
                      ) -> list[torch.Tensor]:
    """A target's modulation vectors (1, C, 1, 1) per level from reference features [layer2, layer3] (N, ...) and
    boxes (N, 4) in their crops: AtomIoUNet's ``get_modulation``, averaged over the N samples. Trackers compute it on
    the first frame and keep it."""
    with torch.no_grad():
        modulation = iou_net.get_modulation([f[: boxes.shape[0]] for f in feat], boxes)
    return [m.detach().mean(0, keepdim=True) for m in modulation]


def initial_proposals(box: torch.Tensor, params: BoxRefinementParams,
                      generator: torch.Generator | None = None) -> torch.Tensor:
    """The estimate ``box`` (4,) followed by ``num_init_random_boxes`` jittered boxes: (1 + n, 4) float32 on CPU."""
    box = box.detach().to(device="cpu", dtype=torch.float32).reshape(4)
    n = params.num_init_random_boxes
    if n == 0:
        return box.reshape(1, 4).clone()
    square = box[2:].prod().sqrt()
    factor = square * torch.tensor([params.box_jitter_pos] * 2 + [params.box_jitter_sz] * 2)
    draw = (torch.rand(n, 4, generator=generator) - 0.5) * factor
    size = (box[2:] + draw[:, 2:]).clamp(min=float(box[2:].min()) / 3)
    center = box[:2] + box[2:] / 2 + draw[:, :2]
    return torch.cat([box.reshape(1, 4), torch.cat([center - size / 2, size], dim=1)])


def _step_tensor(step: float | tuple[float, float], device: torch.device) -> torch.Tensor | float:
    if isinstance(step, tuple):
        return torch.tensor([step[0], step[0], step[1], step[1]], device=device).reshape(1, 1, 4)
    return float(step)


def _grad(predict: IoUPredictor, proposals: torch.Tensor, to_boxes: Callable[[torch.Tensor], torch.Tensor]
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Predicted IoUs (1, P) of ``to_boxes(proposals)`` and their gradient with respect to ``proposals``."""
    if torch.is_inference_mode_enabled():
        raise StateError(
            "IoU-Net box refinement takes gradients with respect to the boxes, which torch.inference_mode() forbids; "
            "run the tracker under torch.no_grad() (or neither) instead"
        )
    with torch.enable_grad():
        variable = proposals.detach().clone().requires_grad_(True)
        ious = predict(to_boxes(variable))
        if ious.shape != proposals.shape[:2]:
            raise FusionAdapterError(
                f"the IoU predictor must map proposals {tuple(proposals.shape)} to IoUs {tuple(proposals.shape[:2])}, "
                f"got {tuple(ious.shape)}"
            )
        (grad,) = torch.autograd.grad(ious.sum(), variable, allow_unused=True)
    return ious.detach(), torch.zeros_like(variable) if grad is None else grad


def optimize_boxes(predict: IoUPredictor, boxes: torch.Tensor, params: BoxRefinementParams,
                   device: torch.device | str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradient ascent of ``predict`` from ``boxes`` (P, 4); returns the boxes (P, 4) and the IoUs predicted at the
    last evaluation (P,), both float32 on the CPU."""
    device = boxes.device if device is None else torch.device(device)
    current = boxes.detach().to(device=device, dtype=torch.float32).reshape(1, -1, 4)
    step = _step_tensor(params.box_refinement_step_length, device)
    decay = params.box_refinement_step_decay
    ious = torch.full(current.shape[:2], float("nan"), device=device)
    if params.box_refinement_space == "default":
        for _ in range(params.box_refinement_iter):
            ious, grad = _grad(predict, current, lambda b: b)
            current = current + step * grad * current[:, :, 2:].repeat(1, 1, 2)
            step = step * decay
        if params.box_refinement_iter == 0:
            ious = predict(current).detach()
        return current.reshape(-1, 4).cpu(), ious.reshape(-1).cpu()

    norm = current[:, :1, 2:].clone()

    def to_boxes(rel: torch.Tensor) -> torch.Tensor:
        size = rel[..., 2:].exp()
        return torch.cat([rel[..., :2] * norm - size / 2, size], dim=-1)

    rel = torch.cat([(current[..., :2] + current[..., 2:] / 2) / norm, current[..., 2:].log()], dim=-1)
    for _ in range(params.box_refinement_iter):
        ious, grad = _grad(predict, rel, to_boxes)
        rel = rel + step * grad
        step = step * decay
    current = to_boxes(rel)
    if params.box_refinement_iter == 0:
        ious = predict(current).detach()
    return current.reshape(-1, 4).cpu(), ious.reshape(-1).cpu()


def select_box(boxes: torch.Tensor, ious: torch.Tensor, params: BoxRefinementParams) -> RefinedBox | None:
    """Mean of the ``iounet_k`` best boxes (sizes clamped to >= 1) within the aspect-ratio limit; None if none is."""
    boxes = boxes.clone()
    boxes[:, 2:] = boxes[:, 2:].clamp(min=1)
    ratio = boxes[:, 2] / boxes[:, 3]
    keep = (ratio < params.maximal_aspect_ratio) & (ratio > 1 / params.maximal_aspect_ratio)
    keep &= torch.isfinite(boxes).all(dim=1) & torch.isfinite(ious)
    boxes, ious = boxes[keep], ious[keep]
    if boxes.shape[0] == 0:
        return None
    k = min(params.iounet_k, boxes.shape[0])
    best, index = torch.topk(ious, k)
    return RefinedBox(boxes[index].mean(0).to(torch.float64), float(best.mean()))


def refine_box(predict: IoUPredictor, box: torch.Tensor, params: BoxRefinementParams,
               generator: torch.Generator | None = None, device: torch.device | str | None = None
               ) -> RefinedBox | None:
    """Refine the estimate ``box`` (4,) by :func:`initial_proposals`, :func:`optimize_boxes` and :func:`select_box`."""
    proposals = initial_proposals(box, params, generator)
    boxes, ious = optimize_boxes(predict, proposals, params, device=device)
    return select_box(boxes, ious, params)
