"""What every family's training objective shares: the crops, the feature grid they map to, the frames per sample,
and the checks of a batch and of a network against them.

A family's objective is a dataclass deriving from :class:`FamilyObjective`: it gives its crops' default
(``crop``), its frame counts, ``family`` (its name in messages) and ``geometry`` (the fields of its network's
``.config`` that must agree with the objective's), and adds its own targets, training pass (``forward(net, batch)``)
and the loss of that pass's outputs (``loss_of(outputs, batch)``); :meth:`loss` is the two together. :meth:`check`
refuses a batch of other crops or frames and a network built for another grid, naming both. A family that can be
distilled (the trainer's ``distill_weight``) adds ``distillation(student, teacher, keep)``: the distance between
two training passes' outputs over the samples ``keep`` selects (:func:`kept_mean`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from ...binding import CropSettings, check_batch
from ...errors import FusionAdapterError
from .networks import inner_network

__all__ = ["FamilyObjective", "kept_mean"]


@dataclass
class FamilyObjective:
    """The shared part of a family's objective (see the module docstring)."""

    crop: CropSettings
    feature_sz: int = 18
    stride: int = 16
    num_train_frames: int = 1
    num_test_frames: int = 1

    family: ClassVar[str]
    geometry: ClassVar[tuple[str, ...]] = ("feature_sz", "stride")

    def __post_init__(self) -> None:
        if self.feature_sz * self.stride != self.crop.crop_size:
            raise FusionAdapterError(
                f"crop_size ({self.crop.crop_size}) must equal feature_sz * stride ({self.feature_sz} * {self.stride})"
            )
        if self.num_train_frames < 1 or self.num_test_frames < 1:
            raise FusionAdapterError(
                f"num_train_frames and num_test_frames must be positive, got {self.num_train_frames}, "
                f"{self.num_test_frames}"
            )

    def loss(self, net: nn.Module, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """The training pass of ``net`` on ``batch`` and its loss (``"total"`` and the logged terms)."""
        return self.loss_of(self.forward(net, batch), batch)

    @property
    def crop_size(self) -> int:
        """Side of the square training crops in pixels."""
        return self.crop.crop_size

    def label_sigma(self, output_sigma_factor: float) -> float:
        """Gaussian label standard deviation in cells of the feature grid, for a sigma factor of the target size."""
        return self.crop.label_sigma(output_sigma_factor, self.feature_sz)

    def network_config(self, net: nn.Module) -> Any:
        """The configuration of ``net`` or of the network inside a wrapper (FusedModel, DDP) that has the
        :attr:`geometry` fields; None for a network without one."""
        inner = inner_network(net, "config")
        config = getattr(inner, "config", None)
        return config if all(hasattr(config, name) for name in self.geometry) else None

    def check(self, net: nn.Module, batch: Mapping[str, Any]) -> None:
        """Refuse a batch that does not hold this objective's frames and crops, and a network built for another
        feature grid than this objective's (the binding of another configuration)."""
        check_batch(batch, self, self.crop_size, f"{self.family} objective")
        config = self.network_config(net)
        if config is None:
            return
        built = tuple(getattr(config, name) for name in self.geometry)
        wanted = tuple(getattr(self, name) for name in self.geometry)
        if built != wanted:
            listed = ", ".join(f"{name} {value}" for name, value in zip(self.geometry, wanted))
            found = ", ".join(f"{name} {value}" for name, value in zip(self.geometry, built))
            raise FusionAdapterError(
                f"{self.family} objective for {listed} got a network built for {found}; use that network's binding "
                "objective"
            )


def kept_mean(per_sample: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """The mean of per-sample values (B,) over the samples ``keep`` (B,) marks; 0 (still in the graph) when it
    marks none."""
    weights = keep.to(per_sample)
    return (per_sample * weights).sum() / weights.sum().clamp(min=1.0)
