"""DiMP training objective: labels on the score grid, reproducible proposals, the loss and what it trains."""

from __future__ import annotations

import math

import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.trackers.dimp.training import (
    DiMPObjective,
    batch_seed,
    box_iou,
    dimp_crop,
    sample_proposals,
    score_labels,
)
from tests.helpers import objective_batch


def _batch(objective: DiMPObjective, sequences: int = 2, seed: int = 0) -> dict:
    return objective_batch(objective, sequences, seed)


def test_objective_protocol_and_released_settings():
    binding = fa.trackers.get("dimp50")
    objective = binding.objective
    assert isinstance(objective, fa.Objective) and objective.crop is binding.crop
    assert (objective.num_train_frames, objective.num_test_frames) == (3, 3)
    assert binding.crop == dimp_crop(288)
    assert binding.crop.center_jitter == {"train": 3.0, "test": 4.5}
    assert binding.crop.scale_jitter == {"train": 0.25, "test": 0.5}
    assert (objective.iou_weight, objective.clf_weight, objective.clf_init_weight, objective.clf_iter_weight) == (
        1.0, 100.0, 100.0, 400.0)
    assert (objective.proposals_per_frame, objective.proposal_min_iou) == (8, 0.1)
    assert objective.proposal_sigma_factors == (0.01, 0.05, 0.1, 0.2, 0.3)
    assert objective.sigma == pytest.approx(0.9) and objective.score_sz == 19
    with pytest.raises(fa.FusionAdapterError, match="crop_size"):
        DiMPObjective(crop=dimp_crop(100))


def test_labels_peak_at_the_box_centre_on_the_score_grid():
    objective = fa.trackers.get("dimp50").objective
    box = torch.tensor([[[108.0, 60.0, 40.0, 40.0]]])  # centre (128, 80): cell (row 5, col 8) of the 19x19 grid
    label = objective.targets(box)["label"][0, 0]
    assert label.shape == (19, 19)
    assert divmod(int(label.argmax()), 19) == (5, 8) and float(label.max()) == pytest.approx(1.0)
    assert float(label[5, 9]) == pytest.approx(math.exp(-0.5 / 0.9**2), rel=1e-5)
    odd = score_labels(box, feature_sz=18, stride=16, sigma=0.9, filter_size=1)[0, 0]  # odd filter: 18 cells, -0.5
    assert odd.shape == (18, 18) and float(odd[5, 8]) == pytest.approx(float(odd[4, 7]))


def test_labels_follow_the_filter_optimizers_own_convention():
    net = fa.trackers.create("dimp_tiny")
    objective = fa.trackers.get("dimp_tiny").objective
    boxes = torch.tensor([[[37.0, 51.0, 30.0, 22.0]], [[90.0, 20.0, 44.0, 60.0]]])
    label = objective.targets(boxes)["label"]
    size = objective.score_sz
    _, optimizer_label, _, _ = net.classifier.filter_optimizer.label_function(boxes, 2, 1, (4, 4), (size, size))
    assert label.shape == optimizer_label.shape == (2, 1, 11, 11)
    assert torch.equal(label.flatten(2).argmax(-1), optimizer_label.flatten(2).argmax(-1))


def test_proposals_are_jittered_boxes_with_their_iou():
    boxes = torch.tensor([[[40.0, 50.0, 60.0, 30.0], [10.0, 10.0, 12.0, 80.0]]])
    proposals, ious = sample_proposals(boxes, torch.Generator().manual_seed(3), num_proposals=64)
    assert proposals.shape == (1, 2, 64, 4) and ious.shape == (1, 2, 64)
    torch.testing.assert_close(ious, box_iou(boxes.unsqueeze(2), proposals))
    assert bool((ious > 0.1).all()) and bool((ious <= 1).all()) and float(ious.std()) > 0.05
    assert torch.equal(proposals, proposals.round()) and bool((proposals[..., 2:] > 1).all())
    again, _ = sample_proposals(boxes, torch.Generator().manual_seed(3), num_proposals=64)
    assert torch.equal(proposals, again)
    assert float(box_iou(torch.tensor([0.0, 0, 10, 10]), torch.tensor([5.0, 0, 10, 10]))) == pytest.approx(1 / 3)


def test_proposals_are_a_function_of_the_batch():
    objective = fa.trackers.get("dimp_tiny").objective
    batch = _batch(objective)
    assert batch_seed(batch) == batch_seed({**batch, "test_boxes": batch["test_boxes"].double()})
    assert batch_seed(batch) != batch_seed({**batch, "meta": batch["meta"][::-1]})
    net = fa.trackers.create("dimp_tiny")
    with torch.no_grad():
        first = objective.forward(net, batch)
        second = DiMPObjective(objective.crop, feature_sz=10).forward(net, batch)
        other = objective.forward(net, {**batch, "meta": [{**m, "index": 7 + i} for i, m in enumerate(batch["meta"])]})
    assert torch.equal(first["proposals"], second["proposals"])
    assert not torch.equal(first["proposals"], other["proposals"])
    assert first["proposals"].shape == (3, 2, 8, 4)
    torch.testing.assert_close(first["iou_target"], 2 * first["proposal_iou"] - 1)
    for a, b in zip(first["target_scores"], second["target_scores"]):
        assert torch.equal(a, b)


def test_loss_on_dimp_tiny_is_finite_and_reaches_classifier_and_iou_net():
    torch.manual_seed(0)
    net = fa.trackers.create("dimp_tiny")
    objective = fa.trackers.get("dimp_tiny").objective
    batch = _batch(objective)
    losses = objective.loss(net, batch)
    assert set(losses) == {"total", "loss_iou", "loss_clf", "loss_clf_init", "loss_clf_iter", "mean_iou"}
    assert all(bool(torch.isfinite(v)) for v in losses.values())
    expected = (float(losses["loss_iou"]) + 100 * float(losses["loss_clf"]) + 100 * float(losses["loss_clf_init"])
                + 400 * float(losses["loss_clf_iter"]))
    assert float(losses["total"].detach()) == pytest.approx(expected, rel=1e-5)
    assert 0.1 < float(losses["mean_iou"]) <= 1.0
    losses["total"].backward()
    classifier = net.classifier
    for p in (classifier.feature_extractor[-2].weight, classifier.filter_initializer.filter_conv.weight,
              classifier.filter_optimizer.log_step_length, net.bb_regressor.iou_predictor.weight,
              net.bb_regressor.conv3_1r[0].weight, net.feature_extractor.layer3[0].conv1.weight):
        assert p.grad is not None and bool(p.grad.abs().sum() > 0)
    again = objective.loss(net, batch)["total"]
    assert torch.equal(again.detach(), losses["total"].detach())  # same batch, same loss: resumable


def test_objective_trains_only_the_adapter_of_a_fused_dimp():
    torch.manual_seed(0)
    net = fa.trackers.create("dimp_tiny")
    objective = fa.trackers.get("dimp_tiny").objective
    batch = _batch(objective, sequences=1)
    with torch.no_grad():
        plain = objective.loss(net, batch)["total"]
    side = torch.nn.Conv2d(3, 8, 16, stride=16)
    adapter = fa.FeatureFusionAdapter(
        main_dim=32, side_dims=(8,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64,
        out_norm_scale=net.config.feature_norm_scale,
    )
    fused = fa.attach(net, adapter, side, tracker="dimp_tiny")
    try:
        fused.train()
        losses = objective.loss(fused, batch)
        losses["total"].backward()
        assert any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in adapter.parameters())
        assert all(p.grad is None for p in net.parameters())
        assert all(p.grad is None for p in side.parameters())
        assert not torch.equal(losses["total"].detach(), plain)
        with fused.disabled(), torch.no_grad():
            assert torch.equal(objective.loss(fused, batch)["total"], plain)
    finally:
        fused.detach()


def test_objective_batch_errors():
    objective = fa.trackers.get("dimp_tiny").objective
    net = fa.trackers.create("dimp_tiny")
    batch = _batch(objective)
    with pytest.raises(KeyError, match="test_boxes"):
        objective.loss(net, {k: v for k, v in batch.items() if k != "test_boxes"})
    with pytest.raises(fa.FusionAdapterError, match=r"train_images must be \(3, B, 3 \(\+ aux channels\), 160, 160\)"):
        objective.loss(net, {**batch, "train_images": batch["train_images"][:2]})
    with pytest.raises(fa.FusionAdapterError, match="use that network's binding objective"):
        objective.loss(fa.trackers.create("dimp_tiny", filter_size=3), batch)
