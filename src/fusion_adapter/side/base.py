"""SideBranch: the common base of the built-in side branches (preprocessing, ``feature_info``, freezing).

The contract every side branch is written against (``feature_info``, ``side_input``, ``aux_channels``,
``aux_modality``, and how branches are run) is core: :mod:`fusion_adapter.branch`; its names are re-exported
here. :class:`SideBranch` implements the common part of the built-in branches: it undoes the tracker's
normalisation, applies the branch's own to the RGB and the aux channels, optionally resizes with kornia, and
keeps itself frozen.
"""

from __future__ import annotations

from collections.abc import Sequence

import kornia
import torch
from torch import nn

from ..binding import IMAGENET_MEAN, IMAGENET_STD
from ..branch import (
    AUX_SCALE,
    SIDE_INPUTS,
    FeatureInfo,
    SideInput,
    aux_channels_of,
    aux_modality_of,
    branch_input,
    check_side_input,
    declared_side_dims,
    feature_info_of,
    input_channels,
    run_sides,
    side_dims,
    side_input_of,
)
from ..errors import FusionAdapterError

__all__ = [
    "AUX_SCALE",
    "SIDE_INPUTS",
    "FeatureInfo",
    "SideBranch",
    "SideInput",
    "aux_channels_of",
    "aux_modality_of",
    "branch_input",
    "check_side_input",
    "declared_side_dims",
    "feature_info_of",
    "input_channels",
    "run_sides",
    "side_dims",
    "side_input_of",
]


def _three(values: Sequence[float], what: str) -> tuple[float, float, float]:
    values = tuple(float(v) for v in values)
    if len(values) != 3:
        raise FusionAdapterError(f"{what} needs three values (one per RGB channel), got {values!r}")
    if what.endswith("std") and any(v <= 0 for v in values):
        raise FusionAdapterError(f"{what} values must be positive, got {values!r}")
    return values  # type: ignore[return-value]


class SideBranch(nn.Module):
    """Base class of built-in side branches: preprocessing, ``feature_info`` and freezing.

    ``tracker_mean``/``tracker_std``: the normalisation the tracker applied to its [0, 1] RGB images
    (undone here); ``mean``/``std``: the normalisation this branch's network expects (applied here);
    ``input_size``: resize the images to this (H, W) with kornia before the network (None keeps the
    tracker's size). ``side_input`` says what the branch reads (module docstring); a branch that reads
    ``aux_channels`` channels normalises them with its own ``aux_mean``/``aux_std`` (one value per
    channel, or one for all). Subclasses implement :meth:`forward_features` on the preprocessed images.
    """

    def __init__(
        self,
        feature_info: Sequence[FeatureInfo],
        *,
        tracker_mean: Sequence[float] = IMAGENET_MEAN,
        tracker_std: Sequence[float] = IMAGENET_STD,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        input_size: tuple[int, int] | None = None,
        side_input: SideInput = "rgb",
        aux_channels: int = 0,
        aux_mean: float | Sequence[float] = 0.0,
        aux_std: float | Sequence[float] = 1.0,
    ) -> None:
        super().__init__()
        self.side_input, self.aux_channels = check_side_input(side_input, aux_channels, type(self).__name__)
        infos = list(feature_info)
        if not infos or not all(isinstance(i, FeatureInfo) for i in infos):
            raise FusionAdapterError("a side branch declares at least one FeatureInfo(channels, stride) per output")
        self._feature_info = infos
        tracker_mean, tracker_std = _three(tracker_mean, "tracker_mean"), _three(tracker_std, "tracker_std")
        mean, std = _three(mean, "mean"), _three(std, "std")
        if input_size is not None:
            if len(input_size) != 2 or any(int(s) <= 0 for s in input_size):
                raise FusionAdapterError(f"input_size must be (height, width) with positive ints, got {input_size!r}")
            input_size = (int(input_size[0]), int(input_size[1]))
        self.input_size = input_size
        # own = (tracker * tracker_std + tracker_mean - mean) / std, folded into one affine map.
        scale = torch.tensor(tracker_std) / torch.tensor(std)
        shift = (torch.tensor(tracker_mean) - torch.tensor(mean)) / torch.tensor(std)
        self.register_buffer("_norm_scale", scale.view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_norm_shift", shift.view(1, 3, 1, 1), persistent=False)
        aux_mean_t = _per_channel(aux_mean, self.aux_channels, "aux_mean")
        aux_std_t = _per_channel(aux_std, self.aux_channels, "aux_std")
        if (aux_std_t <= 0).any():
            raise FusionAdapterError(f"aux_std values must be positive, got {aux_std!r}")
        if self.aux_channels:  # an RGB branch keeps exactly its tensors, so recorded frozen digests stay valid
            self.register_buffer("_aux_mean", aux_mean_t.view(1, -1, 1, 1), persistent=False)
            self.register_buffer("_aux_std", aux_std_t.view(1, -1, 1, 1), persistent=False)
        self._frozen = False

    @property
    def feature_info(self) -> list[FeatureInfo]:
        """Channels and stride of each output, in output order."""
        return list(self._feature_info)

    @property
    def frozen(self) -> bool:
        """True while the branch is frozen (the default): no gradients, always in eval mode."""
        return self._frozen

    def freeze(self) -> SideBranch:
        """Eval mode and requires_grad=False for every parameter; ``train()`` keeps it in eval mode."""
        self._frozen = True
        for parameter in self.parameters():
            parameter.requires_grad_(False)
        super().train(False)
        return self

    def unfreeze(self) -> SideBranch:
        """Make the branch trainable (for training the branch itself or end-to-end fine-tuning)."""
        self._frozen = False
        for parameter in self.parameters():
            parameter.requires_grad_(True)
        return self

    def train(self, mode: bool = True) -> SideBranch:
        """Like nn.Module.train, except that a frozen branch stays in eval mode."""
        return super().train(mode and not self._frozen)

    @property
    def input_channels(self) -> int:
        """Channels of the tensor :meth:`forward` takes: 3, ``aux_channels`` or both."""
        return input_channels(self)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """The branch's input (module docstring) -> this branch's normalisation and input size."""
        expected = self.input_channels
        if images.dim() != 4 or images.shape[1] != expected:
            raise FusionAdapterError(
                f"{type(self).__name__} (side_input={self.side_input!r}) expects (B, {expected}, H, W), "
                f"got {tuple(images.shape)}"
            )
        parts = []
        if self.side_input != "aux":
            rgb = images[:, :3]
            parts.append(rgb * self._norm_scale.to(rgb.dtype) + self._norm_shift.to(rgb.dtype))
        if self.side_input != "rgb":
            aux = images[:, -self.aux_channels:]
            parts.append((aux - self._aux_mean.to(aux.dtype)) / self._aux_std.to(aux.dtype))
        x = parts[0] if len(parts) == 1 else torch.cat(parts, 1)
        if self.input_size is not None and tuple(x.shape[-2:]) != self.input_size:
            x = kornia.geometry.transform.resize(x, self.input_size, interpolation="bilinear", antialias=True)
        return x

    def forward_features(self, x: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        """The network on preprocessed images; one tensor or one per ``feature_info`` entry."""
        raise NotImplementedError

    def forward(self, images: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        """Feature map(s) of the tracker's images: one tensor, or a list when several are declared."""
        return self.forward_features(self.preprocess(images))


def _per_channel(value: float | Sequence[float], channels: int, what: str) -> torch.Tensor:
    values = [float(value)] * max(channels, 1) if isinstance(value, (int, float)) else [float(v) for v in value]
    if channels and len(values) != channels:
        raise FusionAdapterError(f"{what} needs one value or one per aux channel ({channels}), got {value!r}")
    return torch.tensor(values)
