"""DiMP tracker family: dimp50 and dimp18 (pytracking-compatible) and dimp_tiny (small, CPU-fast).

    net = fa.trackers.create("dimp50", checkpoint="dimp50.pth")        # pytracking checkpoint, strict
    tracker = fa.trackers.create_tracker("dimp50", checkpoint="dimp50.pth")  # initialize / track
    losses = fa.trackers.get("dimp50").objective.loss(net, batch)      # training objective (fa.Objective)

Images enter ``feature_extractor`` (the ResNet); the adapter replaces the output of
``classifier.feature_extractor`` (512 channels for DiMP-50, 256 for DiMP-18, InstanceL2Norm, stride 16). The
IoU-Net (``bb_regressor``) keeps reading the raw backbone features.

``dimp50-layer3``, ``dimp18-layer3`` and ``dimp_tiny-layer3`` are the same networks bound one point earlier: the
adapter replaces the backbone's ``layer3`` entry of the dict ``feature_extractor`` returns (raw ReLU features, as
ATOM's binding fuses them), so both heads read fused features, the classifier through its own feature block and
the IoU-Net next to the raw ``layer2``.
"""

from __future__ import annotations

import os
from typing import Any

from ...binding import IMAGENET, TrackerBinding
from ...registry import register_tracker
from ...spec import HookSpec
from ..building import build_configured, choose_weights
from ..pytracking_checkpoint import load_tracker_checkpoint
from .network import DiMPConfig, DiMPnet, build_dimp
from .training import DiMPObjective, dimp_crop

__all__ = [
    "DIMP18_CONFIG",
    "DIMP50_CONFIG",
    "HOOK_SPEC",
    "LAYER3_HOOK_SPEC",
    "TINY_CONFIG",
    "DiMPConfig",
    "DiMPObjective",
    "DiMPnet",
    "build_dimp",
    "dimp18",
    "dimp50",
    "dimp_crop",
    "dimp_tiny",
    "load_checkpoint",
]

DIMP50_CONFIG = DiMPConfig(backbone="resnet50", clf_feat_blocks=0, out_feature_dim=512)
DIMP18_CONFIG = DiMPConfig(backbone="resnet18", clf_feat_blocks=1, out_feature_dim=256)
TINY_CONFIG = DiMPConfig(
    backbone="resnet18",
    backbone_base_width=16,
    backbone_layers=(1, 1, 1, 1),
    backbone_num_classes=None,
    clf_feat_blocks=1,
    out_feature_dim=32,
    iou_input_dim=(32, 32),
    iou_inter_dim=(32, 32),
    feature_sz=10,
)

HOOK_SPEC = HookSpec(image_module="feature_extractor", feature_module="classifier.feature_extractor")
#: Fusing the backbone's layer3, which the classifier and the IoU-Net both read.
LAYER3_HOOK_SPEC = HookSpec(image_module="feature_extractor", feature_module="feature_extractor", feature_key="layer3")


def load_checkpoint(net: DiMPnet, checkpoint: str | os.PathLike[str]) -> DiMPnet:
    """Load weights strictly: a ``.safetensors`` state dict or a pytracking ``.pth(.tar)`` (weights under 'net')."""
    return load_tracker_checkpoint(
        net,
        checkpoint,
        "DiMP",
        hint="Build the network the checkpoint was trained with: dimp18 for ResNet-18 checkpoints "
        "(256-d classification features), dimp50 for ResNet-50 ones (512-d).",
    )


def _build(base: DiMPConfig, checkpoint: str | os.PathLike[str] | None, overrides: dict[str, Any]) -> DiMPnet:
    net = build_configured(build_dimp, base, overrides, "DiMP")
    return load_checkpoint(net, checkpoint) if checkpoint is not None else net


def dimp50(
    checkpoint: str | os.PathLike[str] | None = None, pretrained: bool | str = False, **overrides: Any
) -> DiMPnet:
    """DiMP-50 (ResNet-50, 512-d classification features, 4x4 filter, 288 px crops); ``checkpoint`` loads
    pytracking's dimp50.pth (``pretrained`` is refused: no weights of it are shipped)."""
    return _build(DIMP50_CONFIG, choose_weights("dimp50", checkpoint, pretrained), overrides)


def dimp18(
    checkpoint: str | os.PathLike[str] | None = None, pretrained: bool | str = False, **overrides: Any
) -> DiMPnet:
    """DiMP-18 (ResNet-18, 256-d classification features, otherwise as DiMP-50); ``checkpoint`` loads pytracking's
    dimp18.pth (``pretrained`` is refused: no weights of it are shipped)."""
    return _build(DIMP18_CONFIG, choose_weights("dimp18", checkpoint, pretrained), overrides)


def dimp_tiny(
    checkpoint: str | os.PathLike[str] | None = None, pretrained: bool | str = False, **overrides: Any
) -> DiMPnet:
    """A small DiMP (ResNet-18 at width 16 with one block per stage, 32-d features, 160 px crops) for tests and demos;
    ``pretrained`` loads the package's bundled ``dimp_tiny`` weights."""
    return _build(TINY_CONFIG, choose_weights("dimp_tiny", checkpoint, pretrained), overrides)


def _create_tracker(net: DiMPnet, **params: Any) -> Any:
    """The online DiMP tracker on ``net`` (imported on first use)."""
    from .tracker import create_dimp_tracker

    return create_dimp_tracker(net, **params)


def _binding(builder: Any, config: DiMPConfig, description: str, layer3: bool = False) -> TrackerBinding:
    """The binding of a DiMP network: fusing the classification features, or with ``layer3`` the backbone's layer3
    (raw features, which both heads read)."""
    crop = dimp_crop(config.crop_size)
    if layer3:
        backbone_width = config.backbone_base_width * (4 if config.backbone == "resnet18" else 16)
        fused = {"hook_spec": LAYER3_HOOK_SPEC, "feature_dim": backbone_width, "feature_norm": "none"}
    else:
        fused = {"hook_spec": HOOK_SPEC, "feature_dim": config.out_feature_dim,
                 "feature_norm_scale": config.feature_norm_scale}  # fmt: skip
    return TrackerBinding(
        **fused,
        feature_stride=config.stride,
        build_network=builder,
        tracker_factory=_create_tracker,
        objective=DiMPObjective(
            crop, feature_sz=config.feature_sz, stride=config.stride, filter_size=config.filter_size
        ),
        crop=crop,
        normalization=IMAGENET,
        description=description,
    )


register_tracker("dimp50", _binding(dimp50, DIMP50_CONFIG, "DiMP-50 (pytracking-compatible; ResNet-50, 288 px)"))
register_tracker("dimp18", _binding(dimp18, DIMP18_CONFIG, "DiMP-18 (pytracking-compatible; ResNet-18, 288 px)"))
register_tracker("dimp_tiny", _binding(dimp_tiny, TINY_CONFIG, "small DiMP for tests and demos (ResNet-18/16, 160 px)"))
for _name, _builder, _config in (("dimp50", dimp50, DIMP50_CONFIG), ("dimp18", dimp18, DIMP18_CONFIG),
                                 ("dimp_tiny", dimp_tiny, TINY_CONFIG)):  # fmt: skip
    register_tracker(f"{_name}-layer3", _binding(_builder, _config, f"{_name}, fusing backbone layer3 (both heads)", True))
