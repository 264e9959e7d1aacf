"""ATOM tracker family: atom (pytracking-compatible, ResNet-18) and atom_tiny (small, CPU-fast).

    net = fa.trackers.create("atom", checkpoint="atom_default.pth")    # pytracking checkpoint, strict
    tracker = fa.trackers.create_tracker("atom", checkpoint="atom_default.pth")  # initialize / track
    losses = fa.trackers.get("atom").objective.loss(net, batch)        # IoU-Net training objective (fa.Objective)

Images enter ``feature_extractor`` (the ResNet); the adapter replaces the ``layer3`` entry (256 channels for ATOM,
stride 16) of the dict it returns, so the online classifier and the IoU-Net both read fused features; ``layer2``
stays raw. ``layer3`` holds raw ReLU ResNet features, not InstanceL2Normed ones: the binding says so
(``feature_norm="none"``), so adapters for ATOM (``FeatureFusionAdapter.for_tracker``, recipes) end without the
fixed-scale l2 norm.
"""

from __future__ import annotations

import os
from typing import Any

from ...binding import IMAGENET, TrackerBinding
from ...registry import register_tracker
from ...spec import HookSpec
from ..building import build_configured, choose_weights
from ..pytracking_checkpoint import load_tracker_checkpoint
from .network import CLASSIFICATION_LAYER, ATOMConfig, ATOMnet, build_atom
from .training import ATOMObjective, atom_crop

__all__ = [
    "ATOM_CONFIG",
    "HOOK_SPEC",
    "TINY_CONFIG",
    "ATOMConfig",
    "ATOMObjective",
    "ATOMnet",
    "atom",
    "atom_crop",
    "atom_tiny",
    "build_atom",
    "load_checkpoint",
]

ATOM_CONFIG = ATOMConfig()
TINY_CONFIG = ATOMConfig(
    backbone_base_width=16,
    backbone_layers=(1, 1, 1, 1),
    backbone_num_classes=None,
    iou_input_dim=(32, 32),
    iou_inter_dim=(32, 32),
    feature_sz=10,
    extractor_grad=True,  # no ImageNet backbone to start from: pretraining trains it with the IoU-Net
)

HOOK_SPEC = HookSpec(
    image_module="feature_extractor", feature_module="feature_extractor", feature_key=CLASSIFICATION_LAYER
)

# layer3 holds raw ReLU ResNet features: their per-sample RMS is data dependent (0.5-1.3 on average, varying 14-28 %
# from image to image) and 8-21x the RMS sqrt(1/C) of the default l2 output norm; the IoU-Net (conv + frozen
# BatchNorm) is not scale invariant, so no fixed-scale InstanceL2Norm may end the adapter ('instance' would zero each
# channel's mean). Hence feature_norm="none" in the bindings below.


def load_checkpoint(net: ATOMnet, checkpoint: str | os.PathLike[str]) -> ATOMnet:
    """Load weights strictly: a ``.safetensors`` state dict or a pytracking ``.pth(.tar)`` (weights under 'net')."""
    return load_tracker_checkpoint(
        net,
        checkpoint,
        "ATOM",
        hint="Build the network the checkpoint was trained with: atom for pytracking's ATOM (ResNet-18, "
        "atom_default.pth), atom_tiny for this package's small ATOM.",
    )


def _build(
    base: ATOMConfig, checkpoint: str | os.PathLike[str] | None, overrides: dict[str, Any]
) -> ATOMnet:
    net = build_configured(build_atom, base, overrides, "ATOM")
    return load_checkpoint(net, checkpoint) if checkpoint is not None else net


def atom(
    checkpoint: str | os.PathLike[str] | None = None, pretrained: bool | str = False, **overrides: Any
) -> ATOMnet:
    """ATOM (ResNet-18, IoU-Net on layer2 + layer3, 288 px crops); loads pytracking's atom_default.pth. No weights
    ship with the package: ``pretrained=True`` is an error naming the alternative."""
    return _build(ATOM_CONFIG, choose_weights("atom", checkpoint, pretrained), overrides)


def atom_tiny(
    checkpoint: str | os.PathLike[str] | None = None, pretrained: bool | str = False, **overrides: Any
) -> ATOMnet:
    """A small ATOM (ResNet-18 at width 16 with one block per stage, 64-channel layer3, 32-d IoU predictor, 160 px
    crops) for tests and demos; ``pretrained`` loads the package's bundled ``atom_tiny`` weights."""
    return _build(TINY_CONFIG, choose_weights("atom_tiny", checkpoint, pretrained), overrides)


def _create_tracker(net: ATOMnet, **params: Any) -> Any:
    """The online ATOM tracker on ``net`` (imported on first use)."""
    from .tracker import create_atom_tracker

    return create_atom_tracker(net, **params)


def _binding(builder: Any, config: ATOMConfig, description: str) -> TrackerBinding:
    crop = atom_crop(config.crop_size)
    return TrackerBinding(
        hook_spec=HOOK_SPEC,
        feature_dim=config.feature_dim,
        feature_stride=config.stride,
        build_network=builder,
        tracker_factory=_create_tracker,
        objective=ATOMObjective(crop, feature_sz=config.feature_sz, stride=config.stride),
        crop=crop,
        normalization=IMAGENET,
        feature_norm="none",
        description=description,
    )


register_tracker("atom", _binding(atom, ATOM_CONFIG, "ATOM (pytracking-compatible; ResNet-18, 288 px)"))
register_tracker("atom_tiny", _binding(atom_tiny, TINY_CONFIG, "small ATOM for tests and demos (ResNet-18/16, 160 px)"))
