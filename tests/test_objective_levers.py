"""What the family objectives offer the do-no-harm levers: a distance between two training passes (distillation of
the frozen head) and, for ATOM, a signal from an online classifier learnt in the training pass."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import fusion_adapter as fa
from tests.helpers import objective_batch


def _fused(tracker: str) -> fa.FusedModel:
    torch.manual_seed(0)
    net = fa.trackers.create(tracker)
    side = fa.side_branches.create("trans2seg_tiny")
    adapter = fa.FeatureFusionAdapter.for_tracker(
        tracker, side, d_model=16, num_layers=1, nhead=2, dim_feedforward=32, projection_dim=32
    )
    return fa.attach(net, adapter, side, tracker=tracker).eval()


@pytest.mark.parametrize("tracker", ["tomp_tiny", "dimp_tiny", "atom_tiny", "ostrack_tiny"])
def test_distillation_measures_how_far_the_fused_head_is_from_the_frozen_one(tracker):
    fused = _fused(tracker)
    objective = fused.binding.objective
    batch = objective_batch(objective, sequences=3)
    with torch.no_grad():
        student = objective.forward(fused, batch)
        with fused.disabled():
            teacher = objective.forward(fused, batch)
            again = objective.forward(fused, batch)
    everyone, nobody = torch.ones(3, dtype=torch.bool), torch.zeros(3, dtype=torch.bool)
    assert objective.distillation(again, teacher, everyone) == 0
    assert objective.distillation(student, teacher, everyone) > 0
    assert objective.distillation(student, teacher, nobody) == 0
    # Per sample: the mean over the kept samples of what each alone gives.
    alone = [objective.distillation(student, teacher, torch.arange(3) == i) for i in range(3)]
    first_two = objective.distillation(student, teacher, torch.tensor([True, True, False]))
    assert torch.isclose(first_two, (alone[0] + alone[1]) / 2, rtol=1e-5)
    assert objective.loss_of(student, batch)["total"] == objective.loss(fused, batch)["total"]


def test_the_atom_classifier_signal_is_learnt_on_the_train_frames_and_reaches_the_features():
    objective = dataclasses.replace(fa.trackers.get("atom_tiny").objective, classifier_weight=1.0)
    size = objective.feature_sz
    boxes = torch.tensor([[[70.0, 50.0, 30.0, 30.0], [20.0, 90.0, 40.0, 30.0]]])   # (1 frame, 2 sequences, 4)
    features = torch.relu(torch.randn(2, 64, size, size, generator=torch.Generator().manual_seed(0)))
    features.requires_grad_(True)
    scores = objective.online_classifier(features, features, boxes)   # tested on its own train frame
    labels = objective.classifier_labels(boxes, (size, size))
    assert scores.shape == labels.shape == (1, 2, size, size)
    for sequence in range(2):   # the filter finds its target where the label puts it
        assert scores[0, sequence].argmax() == labels[0, sequence].argmax()
    scores.sum().backward()
    assert features.grad.abs().sum() > 0   # differentiable: the adapter gets the classifier's signal
    with pytest.raises(fa.FusionAdapterError, match="classifier_weight must be >= 0"):
        dataclasses.replace(objective, classifier_weight=-1.0)


def test_dimps_filter_learner_sees_fused_features_of_the_train_and_the_test_frames_in_training():
    fused = _fused("dimp_tiny")
    objective = fused.binding.objective
    batch = objective_batch(objective, sequences=2)
    seen: list[int] = []
    handle = fused.adapter.register_forward_hook(lambda module, args, out: seen.append(out.shape[0]))
    try:
        with torch.no_grad():
            fused_scores = objective.forward(fused, batch)["target_scores"]
    finally:
        handle.remove()
    # One call on the 3 x 2 train crops (the few-shot learner's samples), one on the 3 x 2 test crops.
    assert seen == [objective.num_train_frames * 2, objective.num_test_frames * 2]
    with torch.no_grad(), fused.disabled():
        frozen_scores = objective.forward(fused, batch)["target_scores"]
    assert not torch.allclose(fused_scores[0], frozen_scores[0])   # even the initial filter is learnt on them
