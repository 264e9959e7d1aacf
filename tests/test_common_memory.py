"""SampleMemory: learning-rate weights that sum to 1, protected initial samples, lowest-weight replacement."""

from __future__ import annotations

import pytest
import torch

from fusion_adapter.trackers.common import SampleMemory


def filled(capacity: int = 8, num_init: int = 3, **kwargs) -> SampleMemory:
    memory = SampleMemory(capacity, **kwargs)
    memory.initialize(torch.zeros(num_init, 2, 3, 3), torch.zeros(num_init, 4))
    return memory


def test_initial_samples_share_the_weight_equally():
    memory = filled()
    assert memory.num_stored == memory.num_init == 3
    torch.testing.assert_close(memory.weights, torch.full((3,), 1 / 3, dtype=torch.float64))
    assert memory.features.shape == (3, 2, 3, 3) and memory.boxes.shape == (3, 4) and memory.labels is None


def test_new_samples_enter_at_the_learning_rate_and_older_ones_fade():
    memory = filled(capacity=10, num_init=2, learning_rate=0.1, init_samples_minimum_weight=None)
    memory.update(torch.ones(2, 3, 3), torch.ones(4))
    w = memory.weights
    # first update: the old weights are scaled by 1 / (1 - lr) against lr for the new sample, then normalised
    expected = torch.tensor([0.5 / 0.9, 0.5 / 0.9, 0.1], dtype=torch.float64)
    torch.testing.assert_close(w, expected / expected.sum())
    memory.update(torch.ones(2, 3, 3), torch.ones(4))
    w = memory.weights
    assert float(w[3] / w[2]) == pytest.approx(1 / 0.9)  # each newer sample weighs 1 / (1 - lr) times the previous
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-12)


def test_memory_is_bounded_replaces_the_lightest_sample_and_keeps_the_initial_minimum():
    memory = filled(capacity=8, num_init=3, learning_rate=0.2, init_samples_minimum_weight=0.25)
    slots = []
    for step in range(30):
        slot = memory.update(torch.full((2, 3, 3), float(step + 1)), torch.full((4,), float(step + 1)))
        slots.append(slot)
        w = memory.weights
        assert memory.num_stored <= 8
        assert float(w.sum()) == pytest.approx(1.0, abs=1e-12)
        assert float(w[:3].sum()) >= 0.25 - 1e-12
        assert (w >= 0).all()
    assert slots[:5] == [3, 4, 5, 6, 7]  # empty slots first
    assert min(slots) >= 3  # initial samples are never replaced
    assert (memory.features[:3] == 0).all()
    # once full, each new sample replaces the oldest (lightest) non-initial sample: the last 5 steps are stored
    assert sorted(memory.boxes[3:, 0].tolist()) == [26.0, 27.0, 28.0, 29.0, 30.0]
    assert float(memory.weights[:3].sum()) == pytest.approx(0.25)


def test_without_a_minimum_initial_samples_fade_out_and_may_be_replaced():
    memory = filled(capacity=4, num_init=2, learning_rate=0.5, init_samples_minimum_weight=0)
    slots = [memory.update(torch.ones(2, 3, 3), torch.ones(4)) for _ in range(4)]
    assert slots[:2] == [2, 3] and min(slots[2:]) < 2


def test_custom_learning_rate_labels_and_errors():
    memory = SampleMemory(4, learning_rate=0.01)
    with pytest.raises(RuntimeError, match="initialize"):
        memory.update(torch.ones(3), torch.ones(4))
    memory.initialize(torch.zeros(1, 3), torch.zeros(1, 4), labels=torch.zeros(1, 5, 5))
    memory.update(torch.ones(1, 3), torch.ones(4), label=torch.ones(5, 5), learning_rate=0.5)
    assert float(memory.weights[1]) == pytest.approx(0.5 / (0.5 + 1 / 0.5))
    assert memory.labels.shape == (2, 5, 5) and float(memory.labels[1].sum()) == 25
    with pytest.raises(ValueError, match="label"):
        memory.update(torch.ones(3), torch.ones(4))
    with pytest.raises(ValueError, match="capacity"):
        SampleMemory(0)
    with pytest.raises(ValueError, match="do not fit"):
        SampleMemory(2).initialize(torch.zeros(3, 1), torch.zeros(3, 4))
    with pytest.raises(ValueError, match="learning_rate"):
        SampleMemory(2, learning_rate=0.0)
