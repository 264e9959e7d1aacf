"""A bounded training-sample memory with per-sample weights (DiMP's and ATOM's online learning).

The memory holds the first frame's (augmented) samples and the samples of later frames, each with a box, an
optional label and a weight; the weights always sum to 1 and are what the online optimiser weighs the samples'
losses by. A new sample enters with weight ``learning_rate`` (relative to the rest), which makes older samples
fade exponentially: the first added sample gets ``lr`` against ``1 / (1 - lr)`` for everything before it, every
later one ``1 / (1 - lr)`` times the previous newest sample's weight, and all weights are then renormalised. When
the memory is full the new sample replaces the lowest-weight sample; with ``init_samples_minimum_weight`` w0 > 0
the initial samples are never replaced and keep at least w0 of the total weight together (they are set to w0
shared equally and the others scaled to 1 - w0). Features may have any shape; only the first axis is the sample.
"""

from __future__ import annotations

import torch

from ...errors import FusionAdapterError, StateError

__all__ = ["SampleMemory"]


class SampleMemory:
    """Fixed-capacity sample store with learning-rate weights (see the module docstring)."""

    def __init__(self, capacity: int, learning_rate: float = 0.01, init_samples_minimum_weight: float | None = 0.25
                 ) -> None:
        if capacity < 1:
            raise FusionAdapterError(f"the sample memory needs a capacity of at least 1, got {capacity}")
        if not 0.0 < learning_rate <= 1.0:
            raise FusionAdapterError(f"learning_rate must be in (0, 1], got {learning_rate}")
        if init_samples_minimum_weight is not None and not 0.0 <= init_samples_minimum_weight < 1.0:
            raise FusionAdapterError(
                f"init_samples_minimum_weight must be in [0, 1), got {init_samples_minimum_weight}"
            )
        self.capacity = int(capacity)
        self.learning_rate = float(learning_rate)
        self.init_samples_minimum_weight = init_samples_minimum_weight or None  # 0 means no minimum
        self.num_stored = 0
        self.num_init = 0
        self._previous: int | None = None
        self._features: torch.Tensor | None = None
        self._boxes: torch.Tensor | None = None
        self._labels: torch.Tensor | None = None
        self._weights: torch.Tensor | None = None

    def initialize(self, features: torch.Tensor, boxes: torch.Tensor, labels: torch.Tensor | None = None) -> None:
        """Store the initial samples (N, ...) with boxes (N, 4) and optional labels (N, ...), equal weights."""
        n = features.shape[0]
        if n < 1 or n > self.capacity:
            raise FusionAdapterError(f"{n} initial samples do not fit a memory of capacity {self.capacity}")
        if boxes.shape != (n, 4):
            raise FusionAdapterError(f"boxes must be ({n}, 4) for {n} samples, got {tuple(boxes.shape)}")
        if labels is not None and labels.shape[0] != n:
            raise FusionAdapterError(f"labels must have one entry per sample ({n}), got {tuple(labels.shape)}")
        self._features = features.new_zeros(self.capacity, *features.shape[1:])
        self._features[:n] = features
        self._boxes = boxes.new_zeros(self.capacity, 4)
        self._boxes[:n] = boxes
        self._labels = None
        if labels is not None:
            self._labels = labels.new_zeros(self.capacity, *labels.shape[1:])
            self._labels[:n] = labels
        self._weights = features.new_zeros(self.capacity, dtype=torch.float64, device="cpu")
        self._weights[:n] = 1.0 / n
        self.num_stored = self.num_init = n
        self._previous = None

    def _check(self) -> None:
        if self._features is None:
            raise StateError("the sample memory is empty; call initialize(features, boxes) first")

    def update(self, feature: torch.Tensor, box: torch.Tensor, label: torch.Tensor | None = None,
               learning_rate: float | None = None) -> int:
        """Add one sample (1, ...) or (...) with its box (4,) (and label, if the memory keeps labels); returns the
        slot it went to."""
        self._check()
        assert self._features is not None and self._boxes is not None and self._weights is not None
        if (label is None) != (self._labels is None):
            raise FusionAdapterError("give a label exactly when the memory was initialised with labels")
        lr = self.learning_rate if learning_rate is None else float(learning_rate)
        if not 0.0 < lr <= 1.0:
            raise FusionAdapterError(f"learning_rate must be in (0, 1], got {lr}")
        slot = self._update_weights(lr)
        self._features[slot] = feature.reshape(self._features.shape[1:])
        self._boxes[slot] = box.reshape(4).to(self._boxes)
        if self._labels is not None and label is not None:
            self._labels[slot] = label.reshape(self._labels.shape[1:])
        self.num_stored = min(self.num_stored + 1, self.capacity)
        self._previous = slot
        return slot

    def _update_weights(self, lr: float) -> int:
        weights = self._weights
        assert weights is not None
        minimum = self.init_samples_minimum_weight
        if lr == 1.0:  # keep only the new sample
            weights.zero_()
            weights[0] = 1.0
            self.num_stored = 0
            self.num_init = 0
            return 0
        if self.num_stored < self.capacity:
            slot = self.num_stored
        else:
            first = self.num_init if minimum is not None else 0
            if first >= self.capacity:
                raise FusionAdapterError("the memory holds only initial samples, which must not be replaced; "
                                         "raise its capacity or set init_samples_minimum_weight=None")
            slot = first + int(torch.argmin(weights[first:]))
        if self._previous is None:
            weights /= 1.0 - lr
            weights[slot] = lr
        else:
            weights[slot] = weights[self._previous] / (1.0 - lr)
        weights /= weights.sum()
        n_init = self.num_init
        if minimum is not None and 0 < n_init < self.capacity and float(weights[:n_init].sum()) < minimum:
            rest = weights[n_init:]
            rest *= (1.0 - minimum) / float(rest.sum())
            weights[:n_init] = minimum / n_init
        return slot

    @property
    def features(self) -> torch.Tensor:
        """The stored samples (num_stored, ...)."""
        self._check()
        assert self._features is not None
        return self._features[: self.num_stored]

    @property
    def boxes(self) -> torch.Tensor:
        """Their boxes (num_stored, 4)."""
        self._check()
        assert self._boxes is not None
        return self._boxes[: self.num_stored]

    @property
    def labels(self) -> torch.Tensor | None:
        """Their labels (num_stored, ...), or None when the memory keeps none."""
        self._check()
        return None if self._labels is None else self._labels[: self.num_stored]

    @property
    def weights(self) -> torch.Tensor:
        """Their weights (num_stored,) summing to 1, as float64 on the CPU (cast them for the optimiser)."""
        self._check()
        assert self._weights is not None
        return self._weights[: self.num_stored]
