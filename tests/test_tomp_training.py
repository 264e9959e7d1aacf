"""ToMP training objective: labels, GIoU and LBHinge on hand-made cases, the full training pass."""

from __future__ import annotations

import json

import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.nn.losses import lbhinge_loss
from fusion_adapter.trackers.tomp.training import (
    ToMPObjective,
    gaussian_labels,
    giou_loss,
    ltrb_targets,
)
from fusion_adapter.weights import bundled_weights


def test_gaussian_label_peaks_at_target_cell_with_tomp_sigma():
    objective = ToMPObjective()
    assert objective.sigma == pytest.approx(0.25 / 5 * 18)
    box = torch.tensor([[[100.0, 60.0, 40.0, 24.0]]])  # centre (120, 72) -> cell (7, 4) of 16 px
    label = objective.targets(box)["label"][0, 0]
    assert label.shape == (18, 18)
    row, col = divmod(int(label.argmax()), 18)
    assert (row, col) == (4, 7)
    assert float(label.max()) == pytest.approx(1.0)  # the centre sits exactly on that cell's centre
    assert float(label[4, 8]) == pytest.approx(float(torch.exp(torch.tensor(-0.5 / 0.9**2))), rel=1e-5)


def test_ltrb_targets_decode_to_the_box_and_mask_inside_cells():
    box = torch.tensor([[40.0, 20.0, 64.0, 48.0]])
    ltrb, inside = ltrb_targets(box, feature_sz=8, stride=16, crop_size=128)
    assert ltrb.shape == (1, 4, 8, 8) and inside.shape == (1, 1, 8, 8)
    cx = (torch.arange(8) + 0.5) * 16
    x1 = cx.view(1, -1) - ltrb[0, 0] * 128
    y1 = cx.view(-1, 1) - ltrb[0, 1] * 128
    x2 = cx.view(1, -1) + ltrb[0, 2] * 128
    y2 = cx.view(-1, 1) + ltrb[0, 3] * 128
    for value, expected in ((x1, 40.0), (y1, 20.0), (x2, 104.0), (y2, 68.0)):
        torch.testing.assert_close(value, torch.full((8, 8), expected))
    expected_inside = ((cx.view(1, -1) > 40) & (cx.view(1, -1) < 104) & (cx.view(-1, 1) > 20) & (cx.view(-1, 1) < 68))
    assert torch.equal(inside[0, 0].bool(), expected_inside)


@pytest.mark.parametrize("smooth", [1.0, 0.0])
def test_giou_perfect_is_near_zero_and_shift_is_worse(smooth):
    box = torch.tensor([[40.0, 20.0, 64.0, 48.0]])
    target, region = ltrb_targets(box, 8, 16, 128)
    perfect, ious = giou_loss(target, target, region, smooth)
    assert float(perfect) < 1e-5 and torch.allclose(ious, torch.ones_like(ious))
    shifted, _ = ltrb_targets(box + torch.tensor([[16.0, 0.0, 0.0, 0.0]]), 8, 16, 128)
    small_shift, _ = giou_loss(shifted.clamp(min=1e-3), target, region, smooth)
    bigger, _ = ltrb_targets(box + torch.tensor([[48.0, 32.0, 0.0, 0.0]]), 8, 16, 128)
    big_shift, _ = giou_loss(bigger.clamp(min=1e-3), target, region, smooth)
    assert float(perfect) < float(small_shift) < float(big_shift)


def test_giou_without_region_averages_every_cell():
    pred = torch.rand(1, 4, 3, 3) + 0.1
    loss_all, ious_all = giou_loss(pred, pred * 1.5)
    loss_none, _ = giou_loss(pred, pred * 1.5, torch.zeros(1, 1, 3, 3))
    assert ious_all.numel() == 9 and torch.isclose(loss_all, loss_none)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, H, W\)"):
        giou_loss(torch.rand(1, 3, 2, 2), torch.rand(1, 3, 2, 2))


def test_lbhinge_cases():
    label = gaussian_labels(torch.tensor([[60.0, 60.0, 40.0, 40.0]]), 8, 16, 0.9)
    perfect = torch.where(label < 0.05, torch.zeros_like(label), label)
    assert float(lbhinge_loss(perfect, label)) == 0.0
    negative_scores = torch.where(label < 0.05, -torch.ones_like(label), label)
    assert float(lbhinge_loss(negative_scores, label)) == 0.0  # background below zero costs nothing
    assert 0 < float(lbhinge_loss(label, label)) < 1e-3  # background scores above zero cost a little
    shifted = torch.roll(label, shifts=2, dims=-1)
    assert float(lbhinge_loss(shifted, label)) > 0.01
    assert float(lbhinge_loss(torch.zeros_like(label), label)) > 0


def _batch(objective: ToMPObjective, sequences: int = 2) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    size = objective.crop_size
    box = torch.tensor([size * 0.4, size * 0.4, size * 0.2, size * 0.2])
    return {
        "train_images": torch.rand(2, sequences, 3, size, size),
        "test_images": torch.rand(1, sequences, 3, size, size),
        "train_boxes": box.expand(2, sequences, 4).clone(),
        "test_boxes": (box + torch.tensor([3.0, -2.0, 1.0, 2.0])).expand(1, sequences, 4).clone(),
    }


def test_objective_on_tomp_tiny_gives_finite_loss_and_gradients():
    torch.manual_seed(0)
    net = fa.trackers.create("tomp_tiny")
    binding = fa.trackers.get("tomp_tiny")
    objective = binding.objective
    assert isinstance(objective, fa.Objective) and objective.crop is binding.crop
    assert (objective.num_train_frames, objective.num_test_frames) == (2, 1)
    assert binding.crop.center_jitter == {"train": 0.0, "test": 4.5}
    assert binding.crop.scale_jitter == {"train": 0.0, "test": 0.5}
    assert (objective.giou_weight, objective.clf_weight, objective.hinge_threshold) == (1.0, 100.0, 0.05)
    batch = _batch(objective)
    losses = objective.loss(net, batch)
    loss = losses["total"]
    assert torch.isfinite(loss) and set(losses) == {"total", "loss_giou", "loss_clf", "mean_iou"}
    assert float(loss.detach()) == pytest.approx(float(losses["loss_giou"]) + 100 * float(losses["loss_clf"]), rel=1e-5)
    loss.backward()
    assert net.head.classifier.linear.weight.grad is not None


def test_adapter_objective_matches_how_each_trackers_weights_were_trained():
    # pytracking trained tomp50/101 with GIoU smoothed by +1; the bundled tomp_tiny was trained with plain
    # GIoU because +1 lets boxes collapse at crop-unit scale. The demo's adapter, trained on tomp_tiny with
    # the smoothed loss, gained 1.6 SUC on transparent objects; with plain GIoU, 5.0 (same seed).
    assert fa.trackers.get("tomp50").objective.giou_smooth == 1.0
    assert fa.trackers.get("tomp101").objective.giou_smooth == 1.0
    assert fa.trackers.get("tomp_tiny").objective.giou_smooth == 0.0
    plain = fa.trackers.get("tomp_tiny").objective.giou_smooth
    first = json.loads(bundled_weights("tomp_tiny", "r1").with_suffix(".json").read_text())
    assert first["pretrain_config"]["giou_smooth"] == plain  # release 1 recorded the flag itself
    current = json.loads(bundled_weights("tomp_tiny").with_suffix(".json").read_text())
    assert current["tracker"] == "tomp_tiny" and "giou_smooth" not in current["pretrain_config"]["objective_options"]


def test_objective_trains_only_the_adapter_of_a_fused_network():
    torch.manual_seed(0)
    net = fa.trackers.create("tomp_tiny")
    side = torch.nn.Conv2d(3, 8, 3, stride=8, padding=1)
    adapter = fa.FeatureFusionAdapter(main_dim=64, side_dims=(8,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64)
    fused = fa.attach(net, adapter, side, tracker="tomp_tiny")
    fused.train()
    objective = fa.trackers.get("tomp_tiny").objective
    objective.loss(fused, _batch(objective, sequences=1))["total"].backward()
    assert any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in adapter.parameters())
    assert all(p.grad is None for p in net.parameters())
    fused.detach()


def test_objective_batch_errors():
    objective = fa.trackers.get("tomp_tiny").objective
    net = fa.trackers.create("tomp_tiny")
    batch = _batch(objective)
    with pytest.raises(KeyError, match="test_boxes"):
        objective.loss(net, {k: v for k, v in batch.items() if k != "test_boxes"})
    with pytest.raises(ValueError, match=r"train_images must be \(2, B, 3 \(\+ aux channels\), 160, 160\)"):
        objective.loss(net, {**batch, "train_images": batch["train_images"][:1]})
    with pytest.raises(ValueError, match="train_boxes"):
        objective.loss(net, {**batch, "train_boxes": batch["train_boxes"][:, :1]})
    with pytest.raises(ValueError, match="use that network's binding objective"):
        fa.trackers.get("tomp50").objective.loss(net, _batch(fa.trackers.get("tomp50").objective))
    with pytest.raises(ValueError, match="crop_size"):
        ToMPObjective(crop=fa.CropSettings(100, 5.0))
