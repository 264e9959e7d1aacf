"""The ``module`` side branch: any user nn.Module with declared channels and stride."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from ..errors import ContractError, FusionAdapterError
from ..registry import register_side_branch
from .base import IMAGENET_MEAN, IMAGENET_STD, FeatureInfo, SideBranch, SideInput


class ModuleSideBranch(SideBranch):
    """Wraps ``module`` (images in its own normalisation -> map or list of maps) as a side branch.

    ``channels`` and ``stride`` describe each output (an int for one output, sequences for several);
    ``mean``/``std`` are the normalisation ``module`` expects (default: the tracker's, i.e. none
    applied), ``input_size`` resizes first. A module that reads a second sensor's channels declares it with
    ``side_input`` ("aux" or "both") and ``aux_channels``, and its own ``aux_mean``/``aux_std``. Frozen by default.
    """

    def __init__(
        self,
        module: nn.Module,
        channels: int | Sequence[int],
        stride: int | Sequence[int],
        *,
        frozen: bool = True,
        tracker_mean: Sequence[float] = IMAGENET_MEAN,
        tracker_std: Sequence[float] = IMAGENET_STD,
        mean: Sequence[float] | None = None,
        std: Sequence[float] | None = None,
        input_size: tuple[int, int] | None = None,
        side_input: SideInput = "rgb",
        aux_channels: int = 0,
        aux_mean: float | Sequence[float] = 0.0,
        aux_std: float | Sequence[float] = 1.0,
    ) -> None:
        if not isinstance(module, nn.Module):
            raise TypeError(f"the 'module' side branch wraps an nn.Module, got {type(module).__name__}")
        channel_list = [channels] if isinstance(channels, int) else list(channels)
        stride_list = [stride] if isinstance(stride, int) else list(stride)
        if len(stride_list) == 1 and len(channel_list) > 1:
            stride_list = stride_list * len(channel_list)
        if len(channel_list) != len(stride_list):
            raise FusionAdapterError(
                f"channels {channel_list} and stride {stride_list} describe different numbers of outputs"
            )
        super().__init__(
            [FeatureInfo(int(c), int(s)) for c, s in zip(channel_list, stride_list)],
            tracker_mean=tracker_mean,
            tracker_std=tracker_std,
            mean=tracker_mean if mean is None else mean,
            std=tracker_std if std is None else std,
            input_size=input_size,
            side_input=side_input,
            aux_channels=aux_channels,
            aux_mean=aux_mean,
            aux_std=aux_std,
        )
        self.module = module
        if frozen:
            self.freeze()

    def forward_features(self, x: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        out = self.module(x)
        maps = [out] if isinstance(out, torch.Tensor) else list(out.values() if isinstance(out, dict) else out)
        for index, (feature, info) in enumerate(zip(maps, self._feature_info)):
            if feature.dim() != 4 or feature.shape[1] != info.channels:
                raise ContractError(
                    f"wrapped module output {index} has shape {tuple(feature.shape)}, but {info.channels} channels "
                    "were declared; fix the 'channels' argument"
                )
        if len(maps) != len(self._feature_info):
            raise ContractError(
                f"wrapped module returned {len(maps)} feature maps but {len(self._feature_info)} were declared"
            )
        return maps[0] if len(maps) == 1 else maps


@register_side_branch("module")
def module_branch(module: nn.Module, channels: int | Sequence[int], stride: int | Sequence[int], **kwargs) -> ModuleSideBranch:
    """A user's nn.Module as a side branch: ``create('module', module=net, channels=64, stride=8)``."""
    return ModuleSideBranch(module, channels, stride, **kwargs)
