"""ToMP tracker family: tomp50 and tomp101 (pytracking-compatible) and tomp_tiny (small, CPU-fast).

    net = fa.trackers.create("tomp50", checkpoint="tomp50.pth.tar")   # pytracking checkpoint, strict
    tracker = fa.trackers.get("tomp50").tracker_factory(net)           # initialize(image, box) / track(image)
    loss, stats = fa.trackers.get("tomp50").objective(net, batch)      # training objective

Images enter ``feature_extractor`` (the ResNet); the adapter replaces the output of
``head.feature_extractor`` (d_model channels, InstanceL2Norm, stride 16).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from safetensors.torch import load_file

from ...registry import TrackerBinding, register_tracker
from ...spec import HookSpec
from ...weights import bundled_weights
from ..pytracking_checkpoint import load_pytracking_state_dict, load_state_dict_strict
from .network import ToMPConfig, ToMPnet, build_tomp
from .tracker import ToMPTracker, ToMPTrackerParams, create_tomp_tracker
from .training import ToMPObjective, giou_loss, lbhinge_loss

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
    "lbhinge_loss",
    "load_checkpoint",
    "tomp50",
    "tomp101",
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
)


HOOK_SPEC = HookSpec(image_module="feature_extractor", feature_module="head.feature_extractor")


_TIED = ("head.filter_predictor.query_embed_fg.weight", "head.filter_predictor.query_embed_fg_decoder.weight")


def _with_tied_aliases(state_dict: dict) -> dict:
    """safetensors files store a shared tensor once (e.g. via save_model); restore ToMP's second key."""
    first, second = _TIED
    if first in state_dict and second not in state_dict:
        state_dict[second] = state_dict[first]
    elif second in state_dict and first not in state_dict:
        state_dict[first] = state_dict[second]
    return state_dict


def load_checkpoint(net: ToMPnet, checkpoint: str | os.PathLike[str]) -> ToMPnet:
    """Load weights strictly: a ``.safetensors`` state dict or a pytracking ``.pth.tar`` (weights under 'net')."""
    path = os.fspath(checkpoint)
    if path.endswith(".safetensors"):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"checkpoint {path!r} does not exist")
        state_dict = _with_tied_aliases(load_file(path))
    else:
        state_dict = load_pytracking_state_dict(path)
    load_state_dict_strict(net, state_dict, source=f"checkpoint {path}")
    return net.eval()


def _build(base: ToMPConfig, checkpoint: str | os.PathLike[str] | None, overrides: dict[str, Any]) -> ToMPnet:
    valid = {f.name for f in dataclasses.fields(ToMPConfig)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise TypeError(f"unknown ToMP option(s) {unknown}; valid: checkpoint and {sorted(valid)}")
    net = build_tomp(dataclasses.replace(base, **overrides))
    return load_checkpoint(net, checkpoint) if checkpoint is not None else net


def tomp50(checkpoint: str | os.PathLike[str] | None = None, **overrides: Any) -> ToMPnet:
    """ToMP-50 (ResNet-50, d 256, 6+6 layers, 288 px crops); ``checkpoint`` loads pytracking's tomp50.pth.tar."""
    return _build(TOMP50_CONFIG, checkpoint, overrides)


def tomp101(checkpoint: str | os.PathLike[str] | None = None, **overrides: Any) -> ToMPnet:
    """ToMP-101 (ResNet-101 backbone, otherwise as ToMP-50)."""
    return _build(TOMP101_CONFIG, checkpoint, overrides)


def tomp_tiny(checkpoint: str | os.PathLike[str] | None = None, pretrained: bool = False, **overrides: Any) -> ToMPnet:
    """A small ToMP (ResNet-18 at width 16 with one block per stage, d 64, 2+2 layers, 160 px crops) for tests and demos."""
    if pretrained:
        if checkpoint is not None:
            raise ValueError("pass either pretrained=True or checkpoint=..., not both")
        checkpoint = bundled_weights("tomp_tiny")
    return _build(TINY_CONFIG, checkpoint, overrides)


def _binding(builder, config: ToMPConfig, description: str, giou_smooth: float = 1.0) -> TrackerBinding:
    return TrackerBinding(
        hook_spec=HOOK_SPEC,
        feature_dim=config.d_model,
        feature_stride=config.stride,
        build_network=builder,
        tracker_factory=create_tomp_tracker,
        objective=ToMPObjective(
            crop_size=config.crop_size, feature_sz=config.feature_sz, stride=config.stride, giou_smooth=giou_smooth
        ),
        crop_size=config.crop_size,
        search_area_factor=5.0,
        description=description,
        defaults=dataclasses.asdict(ToMPTrackerParams()),
    )


register_tracker("tomp50", _binding(tomp50, TOMP50_CONFIG, "ToMP-50 (pytracking-compatible; ResNet-50, 288 px)"))
register_tracker("tomp101", _binding(tomp101, TOMP101_CONFIG, "ToMP-101 (pytracking-compatible; ResNet-101, 288 px)"))
# The bundled tomp_tiny weights were trained with plain GIoU (docs/results.md); an adapter on them trains the same way.
register_tracker(
    "tomp_tiny",
    _binding(tomp_tiny, TINY_CONFIG, "small ToMP for tests and demos (ResNet-18/16, d 64, 160 px)", giou_smooth=0.0),
)
