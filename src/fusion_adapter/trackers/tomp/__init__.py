"""ToMP tracker family: tomp50 and tomp101 (pytracking-compatible) and tomp_tiny (small, CPU-fast).

    net = fa.trackers.create("tomp50", checkpoint="tomp50.pth.tar")   # pytracking checkpoint, strict
    tracker = fa.trackers.create_tracker("tomp50", checkpoint="tomp50.pth.tar")  # initialize / track
    losses = fa.trackers.get("tomp50").objective.loss(net, batch)       # training objective (fa.Objective)

Images enter ``feature_extractor`` (the ResNet); the adapter replaces the output of
``head.feature_extractor`` (d_model channels, InstanceL2Norm, stride 16).
"""

from __future__ import annotations

import os
from typing import Any

from ...binding import IMAGENET, TrackerBinding
from ...nn.normalization import head_feature_scale
from ...registry import register_tracker
from ...spec import HookSpec
from ..building import build_configured, choose_weights
from ..pytracking_checkpoint import load_tracker_checkpoint
from .network import ToMPConfig, ToMPnet, build_tomp
from .tracker import ToMPTracker, ToMPTrackerParams, create_tomp_tracker
from .training import ToMPObjective, giou_loss, tomp_crop

__all__ = [
    "TINY_CONFIG",
    "TOMP50_CONFIG",
    "TOMP101_CONFIG",
    "ToMPConfig",
    "ToMPObjective",
    "ToMPTracker",
    "ToMPTrackerParams",
    "ToMPnet",
    "build_tomp",
    "giou_loss",
    "load_checkpoint",
    "tomp50",
    "tomp101",
    "tomp_crop",
    "tomp_tiny",
]

TOMP50_CONFIG = ToMPConfig(backbone="resnet50")
TOMP101_CONFIG = ToMPConfig(backbone="resnet101")
TINY_CONFIG = ToMPConfig(
    backbone="resnet18",
    backbone_base_width=16,
    backbone_layers=(1, 1, 1, 1),
    backbone_num_classes=None,
    d_model=64,
    nhead=4,
    num_encoder_layers=2,
    num_decoder_layers=2,
    dim_feedforward=128,
    feature_sz=10,
    dropout=0.0,  # trained without it: at 0.1 the small head's training scores drowned in dropout noise
)


HOOK_SPEC = HookSpec(image_module="feature_extractor", feature_module="head.feature_extractor")


def load_checkpoint(net: ToMPnet, checkpoint: str | os.PathLike[str]) -> ToMPnet:
    """Load weights strictly: a ``.safetensors`` state dict or a pytracking ``.pth.tar`` (weights under 'net')."""
    return load_tracker_checkpoint(
        net, checkpoint, "ToMP", hint="Build the network the checkpoint was trained with (e.g. tomp50 vs tomp101)."
    )


def _build(base: ToMPConfig, checkpoint: str | os.PathLike[str] | None, overrides: dict[str, Any]) -> ToMPnet:
    net = build_configured(build_tomp, base, overrides, "ToMP")
    return load_checkpoint(net, checkpoint) if checkpoint is not None else net


def tomp50(
    checkpoint: str | os.PathLike[str] | None = None, pretrained: bool | str = False, **overrides: Any
) -> ToMPnet:
    """ToMP-50 (ResNet-50, d 256, 6+6 layers, 288 px crops); ``checkpoint`` loads pytracking's tomp50.pth.tar
    (``pretrained`` is refused: no weights of it are shipped)."""
    return _build(TOMP50_CONFIG, choose_weights("tomp50", checkpoint, pretrained), overrides)


def tomp101(
    checkpoint: str | os.PathLike[str] | None = None, pretrained: bool | str = False, **overrides: Any
) -> ToMPnet:
    """ToMP-101 (ResNet-101 backbone, otherwise as ToMP-50)."""
    return _build(TOMP101_CONFIG, choose_weights("tomp101", checkpoint, pretrained), overrides)


def tomp_tiny(
    checkpoint: str | os.PathLike[str] | None = None, pretrained: bool | str = False, **overrides: Any
) -> ToMPnet:
    """A small ToMP (ResNet-18 at width 16 with one block per stage, d 64, 2+2 layers, 160 px crops) for tests and demos."""
    return _build(TINY_CONFIG, choose_weights("tomp_tiny", checkpoint, pretrained), overrides)


def _binding(builder, config: ToMPConfig, description: str, giou_smooth: float = 1.0) -> TrackerBinding:
    crop = tomp_crop(config.crop_size)
    return TrackerBinding(
        hook_spec=HOOK_SPEC,
        feature_dim=config.d_model,
        feature_stride=config.stride,
        build_network=builder,
        tracker_factory=create_tomp_tracker,
        objective=ToMPObjective(crop, feature_sz=config.feature_sz, stride=config.stride, giou_smooth=giou_smooth),
        crop=crop,
        normalization=IMAGENET,
        feature_norm_scale=head_feature_scale(config.d_model),
        description=description,
    )


register_tracker("tomp50", _binding(tomp50, TOMP50_CONFIG, "ToMP-50 (pytracking-compatible; ResNet-50, 288 px)"))
register_tracker("tomp101", _binding(tomp101, TOMP101_CONFIG, "ToMP-101 (pytracking-compatible; ResNet-101, 288 px)"))
# The bundled tomp_tiny weights were trained with plain GIoU (docs/results.md); an adapter on them trains the same way.
register_tracker(
    "tomp_tiny",
    _binding(tomp_tiny, TINY_CONFIG, "small ToMP for tests and demos (ResNet-18/16, d 64, 160 px)", giou_smooth=0.0),
)
