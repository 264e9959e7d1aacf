"""ATOM training objective: released settings, reproducible proposals, the IoU-Net loss and what it trains."""

from __future__ import annotations

import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.trackers.atom.training import ATOMObjective, atom_crop, batch_seed
from fusion_adapter.trackers.common.proposals import box_iou
from fusion_adapter.trackers.dimp.training import batch_seed as dimp_batch_seed
from tests.helpers import objective_batch


def _batch(objective: ATOMObjective, sequences: int = 2, seed: int = 0) -> dict:
    return objective_batch(objective, sequences, seed, frames=[1, 9])


def _adapter(main_dim: int) -> fa.FeatureFusionAdapter:
    return fa.FeatureFusionAdapter(
        main_dim=main_dim, side_dims=(8,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64, projection_dim=64,
        out_norm=fa.trackers.get("atom_tiny").adapter_defaults()["out_norm"],
    )


def test_objective_protocol_and_released_settings():
    binding = fa.trackers.get("atom")
    objective = binding.objective
    assert isinstance(objective, fa.Objective) and objective.crop is binding.crop
    assert (objective.num_train_frames, objective.num_test_frames) == (1, 1)
    assert binding.crop == atom_crop(288)
    assert binding.crop.center_jitter == {"train": 0.0, "test": 4.5}
    assert binding.crop.scale_jitter == {"train": 0.0, "test": 0.5}
    assert (objective.proposals_per_frame, objective.proposal_min_iou) == (16, 0.1)
    assert objective.proposal_sigma_factors == (0.01, 0.05, 0.1, 0.2, 0.3)
    assert fa.trackers.get("atom_tiny").objective.crop == atom_crop(160)
    with pytest.raises(fa.FusionAdapterError, match="crop_size"):
        ATOMObjective(crop=atom_crop(100))


def test_proposals_are_a_function_of_the_batch():
    objective = fa.trackers.get("atom_tiny").objective
    batch = _batch(objective)
    boxes = batch["test_boxes"]
    targets = objective.targets(boxes)
    assert targets["proposals"].shape == (1, 2, 16, 4) and targets["proposal_iou"].shape == (1, 2, 16)
    torch.testing.assert_close(targets["proposal_iou"], box_iou(boxes.unsqueeze(2), targets["proposals"]))
    torch.testing.assert_close(targets["iou_target"], 2 * targets["proposal_iou"] - 1)
    assert bool((targets["proposal_iou"] > 0.1).all()) and bool((targets["proposal_iou"] <= 1).all())
    again = objective.targets(boxes.clone())
    assert all(torch.equal(targets[k], again[k]) for k in targets)
    assert batch_seed(batch) == batch_seed({**batch, "test_boxes": boxes.double()})
    assert batch_seed(batch) != batch_seed({**batch, "meta": batch["meta"][::-1]})
    assert batch_seed(batch) != dimp_batch_seed(batch)  # each family draws its own proposals
    net = fa.trackers.create("atom_tiny")
    with torch.no_grad():
        first = objective.forward(net, batch)
        second = ATOMObjective(objective.crop, feature_sz=10).forward(net, batch)
        other = objective.forward(net, {**batch, "meta": [{**m, "index": 7 + i} for i, m in enumerate(batch["meta"])]})
    assert torch.equal(first["proposals"], second["proposals"]) and torch.equal(first["iou_pred"], second["iou_pred"])
    assert not torch.equal(first["proposals"], other["proposals"])


def test_loss_on_atom_tiny_is_finite_and_reaches_the_iou_net():
    torch.manual_seed(0)
    net = fa.trackers.create("atom_tiny")
    objective = fa.trackers.get("atom_tiny").objective
    batch = _batch(objective)
    losses = objective.loss(net, batch)
    assert set(losses) == {"total", "loss_iou", "mean_iou"}
    assert all(bool(torch.isfinite(v)) for v in losses.values())
    assert float(losses["total"].detach()) == float(losses["loss_iou"])
    assert 0.1 < float(losses["mean_iou"]) <= 1.0
    losses["total"].backward()
    regressor = net.bb_regressor
    for p in (regressor.iou_predictor.weight, regressor.conv3_1r[0].weight, regressor.conv4_1t[0].weight,
              regressor.fc34_3r[0].weight, net.feature_extractor.layer3[0].conv1.weight):
        assert p.grad is not None and bool(p.grad.abs().sum() > 0)
    again = objective.loss(net, batch)["total"]
    assert torch.equal(again.detach(), losses["total"].detach())  # same batch, same loss: resumable

    frozen = fa.trackers.create("atom_tiny", extractor_grad=False)  # pytracking's ATOM: the backbone stays fixed
    objective.loss(frozen, batch)["total"].backward()
    assert all(p.grad is None for p in frozen.feature_extractor.parameters())
    assert frozen.bb_regressor.iou_predictor.weight.grad is not None


def test_objective_trains_only_the_adapter_of_a_fused_atom():
    torch.manual_seed(0)
    net = fa.trackers.create("atom_tiny")
    objective = fa.trackers.get("atom_tiny").objective
    batch = _batch(objective, sequences=2)
    with torch.no_grad():
        plain = objective.forward(net, batch)["iou_pred"]
        plain_feat = net.extract_backbone_features(batch["test_images"][0])
    side = torch.nn.Conv2d(3, 8, 16, stride=16)
    adapter = _adapter(fa.trackers.get("atom_tiny").feature_dim)
    fused = fa.attach(net, adapter, side, tracker="atom_tiny")
    try:
        fused.train()
        losses = objective.loss(fused, batch)
        losses["total"].backward()
        assert any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in adapter.parameters())
        assert all(p.grad is None for p in net.parameters())
        assert all(p.grad is None for p in side.parameters())
        fused.eval()
        with torch.no_grad():
            fused_iou = objective.forward(fused, batch)["iou_pred"]
            feat = fused.extract_backbone_features(batch["test_images"][0])
        assert not torch.equal(fused_iou, plain)
        assert torch.equal(feat["layer2"], plain_feat["layer2"])  # only layer3 is fused
        assert not torch.equal(feat["layer3"], plain_feat["layer3"])
        with fused.disabled(), torch.no_grad():
            assert torch.equal(objective.forward(fused, batch)["iou_pred"], plain)
    finally:
        fused.detach()
    with torch.no_grad():
        assert torch.equal(objective.forward(net, batch)["iou_pred"], plain)


def test_objective_batch_errors():
    objective = fa.trackers.get("atom_tiny").objective
    net = fa.trackers.create("atom_tiny")
    batch = _batch(objective)
    with pytest.raises(KeyError, match="test_boxes"):
        objective.loss(net, {k: v for k, v in batch.items() if k != "test_boxes"})
    with pytest.raises(fa.FusionAdapterError, match=r"train_images must be \(1, B, 3 \(\+ aux channels\), 160, 160\)"):
        objective.loss(net, {**batch, "train_images": batch["train_images"].repeat(2, 1, 1, 1, 1)})
    with pytest.raises(fa.FusionAdapterError, match="use that network's binding objective"):
        fa.trackers.get("atom").objective.loss(net, {**batch, **{k: torch.zeros(1, 2, 3, 288, 288) for k in (
            "train_images", "test_images")}})
    with pytest.raises(fa.FusionAdapterError, match="boxes must be"):
        objective.targets(batch["test_boxes"][0])
