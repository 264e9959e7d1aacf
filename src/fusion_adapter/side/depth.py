"""Depth side branches: a ResNet on the second sensor's aux channels, returning stride-16 layer3 features.

The branch reads ``side_input="aux"``: the depth channels of the tracker's crops as the readers prepare
them (one grey channel, or three JET channels, uint8 / 255 in [0, 1], holes 0), normalised with the
branch's own ``aux_mean``/``aux_std``. Defaults are ImageNet's statistics (averaged over RGB for one
channel), so a user's ImageNet ResNet checkpoint sees inputs in the range it was trained on.

The network is the library's ResNet (torchvision key names) up to layer3 (stride 16); layer4 and the
classifier are not built, and their keys in a checkpoint are ignored on purpose. ``depth_resnet18`` /
``depth_resnet50`` load the user's checkpoint; ``depth_tiny`` (ResNet of width 16, one block per stage)
ships weights trained by ``fusion-adapter train-side --branch depth_tiny`` on the synthetic RGB-D data.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from ..binding import IMAGENET_MEAN, IMAGENET_STD
from ..errors import FusionAdapterError
from ..nn.resnet import BasicBlock, Bottleneck, ResNet
from ..registry import register_side_branch
from ..weights import bundled_weights
from .base import FeatureInfo, SideBranch
from .weights import (
    BranchLoadReport,
    ConfigRecord,
    install_weights,
    library_metadata,
    map_checkpoint,
    read_state_dict,
    save_branch_weights,
)

WEIGHTS_FORMAT = "fusion_adapter.depth_resnet"
#: ImageNet's mean/std averaged over RGB: the default normalisation of a one-channel depth branch.
GREY_MEAN, GREY_STD = round(sum(IMAGENET_MEAN) / 3, 3), round(sum(IMAGENET_STD) / 3, 3)
_BLOCKS = {"basic": BasicBlock, "bottleneck": Bottleneck}
# Checkpoint parts the branch does not have: torchvision's classifier, layer4, the train-side head.
_IGNORED_PREFIXES = {"fc.": "classifier", "layer4.": "layer4", "seg_head.": "head"}
_PREFIX = "backbone."


@dataclass(frozen=True)
class DepthResNetConfig(ConfigRecord):
    """The ResNet's block type, blocks per stage (layer4's count is kept for the name only) and width."""

    block: Literal["basic", "bottleneck"] = "basic"
    layers: tuple[int, int, int, int] = (2, 2, 2, 2)
    base_width: int = 64

    def __post_init__(self) -> None:
        if self.block not in _BLOCKS:
            raise FusionAdapterError(f"block must be one of {sorted(_BLOCKS)}, got {self.block!r}")


RESNET18 = DepthResNetConfig("basic", (2, 2, 2, 2), 64)
RESNET50 = DepthResNetConfig("bottleneck", (3, 4, 6, 3), 64)
TINY = DepthResNetConfig("basic", (1, 1, 1, 1), 16)


def default_aux_normalisation(channels: int) -> tuple[list[float], list[float]]:
    """ImageNet's mean/std for three (JET) channels, their RGB average for any other count (grey depth)."""
    if channels == 3:
        return list(IMAGENET_MEAN), list(IMAGENET_STD)
    return [GREY_MEAN] * channels, [GREY_STD] * channels


class DepthResNetBranch(SideBranch):
    """A ResNet on the aux channels (``side_input="aux"``): one map of layer3's channels at stride 16.

    ``aux_channels``: 1 (grey depth) or 3 (JET); ``aux_mean``/``aux_std``: the branch's normalisation of
    the [0, 1] aux channels (None: :func:`default_aux_normalisation`); ``input_size`` resizes first.
    """

    aux_modality = "depth"  # the sensor whose channels it reads

    def __init__(
        self,
        config: DepthResNetConfig = RESNET18,
        *,
        aux_channels: int = 1,
        aux_mean: float | Sequence[float] | None = None,
        aux_std: float | Sequence[float] | None = None,
        input_size: tuple[int, int] | None = None,
        frozen: bool = True,
    ) -> None:
        if not isinstance(aux_channels, int) or aux_channels < 1:
            raise FusionAdapterError(
                "a depth branch reads at least one aux channel (1 grey depth, 3 JET), "
                f"got aux_channels={aux_channels!r}"
            )
        default_mean, default_std = default_aux_normalisation(aux_channels)
        aux_mean = default_mean if aux_mean is None else aux_mean
        aux_std = default_std if aux_std is None else aux_std
        backbone = ResNet(
            _BLOCKS[config.block],
            config.layers,
            output_layers=("layer3",),
            base_width=config.base_width,
            num_classes=None,
            in_channels=aux_channels,
        )
        del backbone.layer4  # never computed: the branch stops at layer3 (stride 16)
        super().__init__(
            [FeatureInfo(backbone.out_channels("layer3"), backbone.out_stride("layer3"), "layer3")],
            input_size=input_size,
            side_input="aux",
            aux_channels=aux_channels,
            aux_mean=aux_mean,
            aux_std=aux_std,
        )
        self.config = config
        self.backbone = backbone
        self.load_report: DepthLoadReport | None = None
        if frozen:
            self.freeze()

    @property
    def aux_normalisation(self) -> dict[str, list[float]]:
        """The branch's aux mean and std, one value per channel (recorded with saved weights)."""
        values = {"mean": self._aux_mean, "std": self._aux_std}
        return {k: [round(float(v), 6) for v in t.flatten()] for k, t in values.items()}

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        return self.backbone(x)["layer3"]

    def save(self, path: str | Path, extra: Mapping[str, torch.Tensor] | None = None, **metadata: Any) -> Path:
        """Write the weights (plus ``extra`` tensors, e.g. a ``seg_head.*`` head), config and aux normalisation."""
        meta = {
            "format": WEIGHTS_FORMAT,
            "config": json.dumps(self.config.to_dict()),
            "aux": json.dumps({"channels": self.aux_channels, **self.aux_normalisation}),
            **metadata,
        }
        return save_branch_weights(self, path, meta, extra)


@dataclass
class DepthLoadReport(BranchLoadReport):
    """What a depth checkpoint load did (see :class:`~.weights.BranchLoadReport`), and whether conv1 was averaged."""

    conv1_averaged: bool = False


def _map_key(key: str) -> tuple[str | None, str | None]:
    """A checkpoint key -> (our key, None), or (None, why it is ignored)."""
    if key.startswith("module."):
        key = key[len("module.") :]
    if key.startswith(_PREFIX):
        key = key[len(_PREFIX) :]
    for prefix, reason in _IGNORED_PREFIXES.items():
        if key.startswith(prefix):
            return None, reason
    return _PREFIX + key, None


def load_depth_resnet_weights(
    branch: DepthResNetBranch, source: str | Path | Mapping[str, torch.Tensor], *, strict: bool = True
) -> DepthLoadReport:
    """Load a ResNet state dict with torchvision key names (or a file this library wrote) into ``branch``.

    ``fc.*`` and ``layer4.*`` (and a train-side ``seg_head.*``) are ignored on purpose; a ``module.``
    prefix and a wrapping ``state_dict``/``model`` entry are accepted. A 3-channel ``conv1`` is averaged
    over its RGB inputs when the branch reads one channel. BatchNorm's ``num_batches_tracked`` may be
    absent (older torchvision files). With ``strict``, missing, unexpected or mis-shaped keys raise
    ``FusionAdapterError`` listing them. The report is returned and kept as ``branch.load_report``.
    """
    state, _ = read_state_dict(source)
    report = DepthLoadReport()
    own = branch.state_dict()
    mapped = map_checkpoint(state, own, _map_key, report)
    conv1 = _PREFIX + "conv1.weight"
    if conv1 in mapped and mapped[conv1].dim() == 4 and mapped[conv1].shape[1] == 3 and own[conv1].shape[1] == 1:
        mapped[conv1] = mapped[conv1].mean(dim=1, keepdim=True)
        report.conv1_averaged = True
        report.notes.append("conv1 averaged over its 3 RGB input channels into the branch's 1 channel")
    for key, tensor in mapped.items():
        if tuple(tensor.shape) != tuple(own[key].shape):
            report.mismatched[key] = (tuple(tensor.shape), tuple(own[key].shape))
    report.missing = [k for k in own if k not in mapped and not k.endswith("num_batches_tracked")]
    report.loaded = [k for k in mapped if k not in report.mismatched]
    if strict and not report.ok:
        hints = []
        if conv1 in report.mismatched:
            found = report.mismatched[conv1][0]
            hints.append(
                f"The checkpoint's conv1 reads {found[1] if len(found) == 4 else '?'} channel(s), the branch's "
                f"{branch.aux_channels}: set aux_channels to match (1 grey depth, 3 JET)"
            )
        if report.mismatched.keys() - {conv1} or report.missing:
            hints.append(
                "The checkpoint is probably another ResNet: depth_resnet18 takes ResNet-18 checkpoints, "
                "depth_resnet50 ResNet-50 ones"
            )
        hint = "".join(f" {h}." for h in hints)
        raise FusionAdapterError(
            f"cannot load the ResNet checkpoint into {type(branch).__name__}: {report}.{hint} "
            "Pass strict=False to load the rest."
        )
    install_weights(branch, mapped, report, "depth")
    return report


def load_depth_branch(path: str | Path, **kwargs: Any) -> DepthResNetBranch:
    """A branch rebuilt from a safetensors file this library wrote (its metadata holds config and aux channels)."""
    metadata = library_metadata(
        path, WEIGHTS_FORMAT,
        "create the branch with fa.side_branches.create('depth_resnet18', checkpoint=path) (or depth_resnet50) instead",
    )
    aux = json.loads(metadata["aux"])
    options = {"aux_channels": int(aux["channels"]), "aux_mean": aux["mean"], "aux_std": aux["std"], **kwargs}
    branch = DepthResNetBranch(DepthResNetConfig.from_dict(json.loads(metadata["config"])), **options)
    load_depth_resnet_weights(branch, path)
    return branch


def _build(
    config: DepthResNetConfig,
    checkpoint: str | Path | Mapping[str, torch.Tensor] | None,
    strict: bool,
    branch_class: type[DepthResNetBranch] = DepthResNetBranch,
    **kwargs: Any,
) -> DepthResNetBranch:
    branch = branch_class(config, **kwargs)
    if checkpoint is not None:
        load_depth_resnet_weights(branch, checkpoint, strict=strict)
    return branch


@register_side_branch("depth_resnet18")
def depth_resnet18(
    checkpoint: str | Path | None = None, *, aux_channels: int = 1, strict: bool = True, **kwargs: Any
) -> DepthResNetBranch:
    """ResNet-18 up to layer3 (256 ch, stride 16) on 1 (grey) or 3 (JET) depth channels; ``checkpoint``: a
    ResNet-18 state dict with torchvision names (a 3-channel conv1 is averaged into 1 channel for grey depth)."""
    return _build(RESNET18, checkpoint, strict, aux_channels=aux_channels, **kwargs)


@register_side_branch("depth_resnet50")
def depth_resnet50(
    checkpoint: str | Path | None = None, *, aux_channels: int = 1, strict: bool = True, **kwargs: Any
) -> DepthResNetBranch:
    """ResNet-50 up to layer3 (1024 ch, stride 16) on 1 (grey) or 3 (JET) depth channels; ``checkpoint``: a
    ResNet-50 state dict with torchvision names (a 3-channel conv1 is averaged into 1 channel for grey depth)."""
    return _build(RESNET50, checkpoint, strict, aux_channels=aux_channels, **kwargs)


@register_side_branch("depth_tiny")
def depth_tiny(
    checkpoint: str | Path | None = None,
    *,
    pretrained: bool = False,
    aux_channels: int = 1,
    strict: bool = True,
    **kwargs: Any,
) -> DepthResNetBranch:
    """A small ResNet (width 16, one basic block per stage; 64 ch at stride 16) on grey depth; ``pretrained=True``
    loads the bundled weights, trained to segment the target from depth alone on the synthetic RGB-D data."""
    if pretrained:
        if checkpoint is not None:
            raise FusionAdapterError("pass either pretrained=True or checkpoint=..., not both")
        checkpoint = bundled_weights("depth_tiny")
    return _build(TINY, checkpoint, strict, aux_channels=aux_channels, **kwargs)
