"""IoU-Net box refinement: gradient ascent toward a hand-made IoU maximum, proposal jitter, box selection."""

from __future__ import annotations

import pytest
import torch

from fusion_adapter.nn.iounet import AtomIoUNet
from fusion_adapter.trackers.common import (
    BoxRefinementParams,
    initial_proposals,
    iounet_predictor,
    optimize_boxes,
    refine_box,
    select_box,
)

TARGET = torch.tensor([50.0, 40.0, 30.0, 20.0])


def smooth_iou(proposals: torch.Tensor) -> torch.Tensor:
    """A smooth score in [-1, 1] peaking at TARGET, differentiable in the proposals (1, P, 4) -> (1, P)."""
    return 2 * torch.exp(-4 * (((proposals - TARGET) / TARGET[2:].repeat(2)) ** 2).sum(-1)) - 1


def true_iou(a: torch.Tensor, b: torch.Tensor) -> float:
    tl = torch.maximum(a[:2], b[:2])
    br = torch.minimum(a[:2] + a[2:], b[:2] + b[2:])
    inter = float((br - tl).clamp(min=0).prod())
    return inter / (float(a[2:].prod()) + float(b[2:].prod()) - inter)


def test_proposals_start_with_the_estimate_and_jitter_within_bounds():
    box = torch.tensor([10.0, 20.0, 40.0, 10.0])
    params = BoxRefinementParams()
    proposals = initial_proposals(box, params, torch.Generator().manual_seed(0))
    assert proposals.shape == (10, 4) and torch.equal(proposals[0], box)
    square = (40.0 * 10.0) ** 0.5
    centres = proposals[1:, :2] + proposals[1:, 2:] / 2
    assert ((centres - torch.tensor([30.0, 25.0])).abs() <= 0.05 * square + 1e-5).all()
    assert (proposals[1:, 2:] >= 10.0 / 3 - 1e-6).all()
    assert ((proposals[1:, 2:] - box[2:]).abs() <= 0.25 * square + 1e-5).all()
    same = initial_proposals(box, params, torch.Generator().manual_seed(0))
    assert torch.equal(proposals, same)  # the generator alone decides
    assert initial_proposals(box, BoxRefinementParams(num_init_random_boxes=0)).shape == (1, 4)


@pytest.mark.parametrize(
    "space,step", [("default", 1.0), ("relative", (0.03, 0.04))], ids=["default space", "relative log space"]
)
def test_gradient_ascent_moves_boxes_to_the_maximum(space, step):
    start = torch.tensor([[44.0, 45.0, 36.0, 16.0], [55.0, 36.0, 25.0, 25.0]])
    params = BoxRefinementParams(box_refinement_space=space, box_refinement_step_length=step)
    few, _ = optimize_boxes(smooth_iou, start, params)
    for before, after in zip(start, few):
        assert true_iou(after, TARGET) > true_iou(before, TARGET) + 0.05
    many, ious = optimize_boxes(smooth_iou, start, BoxRefinementParams(
        box_refinement_space=space, box_refinement_step_length=step, box_refinement_iter=40))
    torch.testing.assert_close(many, TARGET.expand(2, 4), atol=0.05, rtol=0)
    assert ious.shape == (2,) and (ious > 0.99).all()


def test_refine_box_under_no_grad_writes_no_parameter_gradients():
    weight = torch.nn.Parameter(torch.tensor(4.0))

    def predict(proposals):
        return 2 * torch.exp(-weight * (((proposals - TARGET) / TARGET[2:].repeat(2)) ** 2).sum(-1)) - 1

    estimate = torch.tensor([46.0, 43.0, 33.0, 18.0])
    with torch.no_grad():
        refined = refine_box(predict, estimate, BoxRefinementParams(box_refinement_iter=10),
                             torch.Generator().manual_seed(1))
    assert weight.grad is None
    assert refined is not None and true_iou(refined.box, TARGET) > 0.95 > true_iou(estimate, TARGET)
    assert refined.box.dtype == torch.float64 and -1 <= refined.iou <= 1


def test_selection_averages_the_best_boxes_and_rejects_extreme_aspect_ratios():
    params = BoxRefinementParams(iounet_k=2, maximal_aspect_ratio=6)
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0], [2.0, 2.0, 12.0, 12.0], [0, 0, 70.0, 10.0], [5, 5, 8.0, 8.0]])
    ious = torch.tensor([0.5, 0.7, 0.9, 0.1])  # the best one is 7:1 and dropped
    chosen = select_box(boxes, ious, params)
    torch.testing.assert_close(chosen.box, torch.tensor([1.0, 1.0, 11.0, 11.0], dtype=torch.float64))
    assert chosen.iou == pytest.approx(0.6)
    assert select_box(boxes[2:3], ious[2:3], params) is None
    assert select_box(torch.tensor([[0.0, 0.0, 0.5, 0.5]]), torch.tensor([0.3]), params).box[2] == 1  # sizes >= 1


def test_iounet_predictor_drives_an_atom_iounet():
    torch.manual_seed(0)
    net = AtomIoUNet(input_dim=(8, 16), pred_input_dim=(16, 16), pred_inter_dim=(16, 16)).eval()
    feat = [torch.randn(1, 8, 16, 16), torch.randn(1, 16, 8, 8)]
    box = torch.tensor([[40.0, 40.0, 30.0, 30.0]])
    with torch.no_grad():
        modulation = net.get_modulation(feat, box)
        iou_feat = net.get_iou_feat(feat)
        refined = refine_box(iounet_predictor(net, modulation, iou_feat), box[0], BoxRefinementParams())
    assert refined is not None and torch.isfinite(refined.box).all()
    assert all(p.grad is None for p in net.parameters())


def test_parameter_checks():
    with pytest.raises(ValueError, match="box_refinement_space"):
        BoxRefinementParams(box_refinement_space="log")
    with pytest.raises(ValueError, match="pair"):
        BoxRefinementParams(box_refinement_step_length=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="IoUs"):
        optimize_boxes(lambda p: p.sum(), TARGET[None], BoxRefinementParams())


def test_modulation_is_the_mean_over_reference_samples_and_inference_mode_is_refused():
    from fusion_adapter.trackers.common import iounet_modulation

    torch.manual_seed(0)
    net = AtomIoUNet(input_dim=(8, 16), pred_input_dim=(16, 16), pred_inter_dim=(16, 16)).eval()
    feat = [torch.randn(3, 8, 16, 16), torch.randn(3, 16, 8, 8)]
    boxes = torch.tensor([[40.0, 40.0, 30.0, 30.0], [42.0, 40.0, 30.0, 30.0]])
    modulation = iounet_modulation(net, feat, boxes)  # the first two samples only: one box each
    with torch.no_grad():
        expected = net.get_modulation([f[:2] for f in feat], boxes)
    for got, want in zip(modulation, expected):
        assert got.shape == (1, want.shape[1], 1, 1) and not got.requires_grad
        torch.testing.assert_close(got, want.mean(0, keepdim=True))
    with torch.inference_mode(), pytest.raises(RuntimeError, match="inference_mode"):
        refine_box(smooth_iou, TARGET, BoxRefinementParams())
