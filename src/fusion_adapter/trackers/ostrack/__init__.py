"""OSTrack tracker family (one-stream ViT): ostrack256 and ostrack384 (botaoye/OSTrack-compatible) and ostrack_tiny.

    net = fa.trackers.create("ostrack256", checkpoint="OSTrack_ep0300.pth.tar")   # OSTrack's checkpoint, strict
    net = fa.trackers.create("ostrack256", ce_loc=())                            # vitb_256_mae_32x4_ep300 (no CE)
    tracker = fa.trackers.create_tracker("ostrack256", checkpoint="OSTrack_ep0300.pth.tar")  # initialize / track
    losses = fa.trackers.get("ostrack256").objective.loss(net, batch)             # OSTrack's loss (fa.Objective)

Template and search images enter one ViT together (``backbone(z=template, x=search)``); the side branches see the
search crop (``image_input="x"``). The adapter replaces the search tokens of the backbone's output (after its final
norm, CE-dropped tokens back as zeros) as the head's (C, 16, 16) map (``feature_tokens``); the template tokens pass
through untouched. The tokens are LayerNorm outputs, not InstanceL2Normed ones, so the bindings declare
``feature_norm="none"`` and adapters for them end without the fixed-scale l2 norm.
"""

from __future__ import annotations

import functools
import os
from typing import Any

from ...binding import IMAGENET, TrackerBinding
from ...registry import register_tracker
from ...spec import HookSpec, TokenMap
from ..building import build_configured, choose_weights
from ..pytracking_checkpoint import load_tracker_checkpoint
from .network import CenterPredictor, OSTrack, OSTrackConfig, VisionTransformer, build_ostrack, ctr_point_mask
from .tracker import OSTrackTracker, OSTrackTrackerParams, create_ostrack_tracker, sample_target
from .training import OSTrackObjective, ostrack_crop, ostrack_losses

__all__ = [
    "OSTRACK256_CONFIG",
    "OSTRACK384_CONFIG",
    "TINY_CONFIG",
    "CenterPredictor",
    "OSTrack",
    "OSTrackConfig",
    "OSTrackObjective",
    "OSTrackTracker",
    "OSTrackTrackerParams",
    "VisionTransformer",
    "build_ostrack",
    "ctr_point_mask",
    "hook_spec",
    "load_checkpoint",
    "ostrack256",
    "ostrack384",
    "ostrack_crop",
    "ostrack_losses",
    "ostrack_tiny",
    "sample_target",
]

#: vitb_256_mae_ce_32x4_ep300: template 128 px at factor 2, search 256 px at factor 4.
OSTRACK256_CONFIG = OSTrackConfig()
#: vitb_384_mae_ce_32x4_ep300: template 192 px at factor 2, search 384 px at factor 5 (its yaml's TEST settings).
OSTRACK384_CONFIG = OSTrackConfig(template_size=192, search_size=384)
TINY_CONFIG = OSTrackConfig(
    embed_dim=128,
    depth=4,
    num_heads=4,
    head_channels=64,
    ce_loc=(2,),
    template_size=64,
    search_size=128,
    pos_embed_size=128,
)
TEMPLATE_FACTOR = 2.0
SEARCH_FACTORS = {"ostrack256": 4.0, "ostrack384": 5.0, "ostrack_tiny": 4.0}


def hook_spec(config: OSTrackConfig) -> HookSpec:
    """Where the adapter goes in an OSTrack network of ``config``: the backbone's search tokens as the head's map."""
    side = config.search_feat_size
    return HookSpec(
        image_module="backbone",
        feature_module="backbone",
        feature_key=0,
        image_input="x",
        feature_tokens=TokenMap(start=-side * side, height=side, width=side),
    )


def load_checkpoint(net: OSTrack, checkpoint: str | os.PathLike[str]) -> OSTrack:
    """Load weights strictly: a ``.safetensors`` state dict or OSTrack's ``.pth.tar`` (weights under 'net')."""
    return load_tracker_checkpoint(
        net, checkpoint, "OSTrack",
        hint="Build the network the checkpoint was trained with (ostrack256 vs ostrack384; ce_loc=() without CE).",
    )  # fmt: skip


def _build(base: OSTrackConfig, checkpoint: str | os.PathLike[str] | None, overrides: dict[str, Any]) -> OSTrack:
    net = build_configured(build_ostrack, base, overrides, "OSTrack")
    return load_checkpoint(net, checkpoint) if checkpoint is not None else net


def ostrack256(
    checkpoint: str | os.PathLike[str] | None = None, pretrained: bool | str = False, **overrides: Any
) -> OSTrack:
    """OSTrack-256 (ViT-B/16, CE at blocks 3/6/9 keeping 0.7; ``ce_loc=()`` without CE); ``checkpoint`` loads
    OSTrack's ``OSTrack_ep0300.pth.tar`` (``pretrained`` is refused: no weights of it are shipped)."""
    return _build(OSTRACK256_CONFIG, choose_weights("ostrack256", checkpoint, pretrained), overrides)


def ostrack384(
    checkpoint: str | os.PathLike[str] | None = None, pretrained: bool | str = False, **overrides: Any
) -> OSTrack:
    """OSTrack-384 (as OSTrack-256 with 192 / 384 px crops, 12 x 12 / 24 x 24 tokens)."""
    return _build(OSTRACK384_CONFIG, choose_weights("ostrack384", checkpoint, pretrained), overrides)


def ostrack_tiny(
    checkpoint: str | os.PathLike[str] | None = None, pretrained: bool | str = False, **overrides: Any
) -> OSTrack:
    """A small OSTrack (embed 128, 4 blocks, 4 heads, CE at block 2, 64 / 128 px crops) for tests and demos;
    ``pretrained=True`` loads the bundled weights (docs/results.md)."""
    return _build(TINY_CONFIG, choose_weights("ostrack_tiny", checkpoint, pretrained), overrides)


def _binding(name: str, builder, config: OSTrackConfig, description: str) -> TrackerBinding:
    crop = ostrack_crop(config.search_size, SEARCH_FACTORS[name])
    return TrackerBinding(
        hook_spec=hook_spec(config),
        feature_dim=config.embed_dim,
        feature_stride=config.stride,
        build_network=builder,
        tracker_factory=functools.partial(
            create_ostrack_tracker, template_factor=TEMPLATE_FACTOR, search_factor=SEARCH_FACTORS[name]
        ),
        objective=OSTrackObjective(
            crop=crop,
            feature_sz=config.search_feat_size,
            stride=config.stride,
            template_size=config.template_size,
            template_factor=TEMPLATE_FACTOR,
        ),
        crop=crop,
        normalization=IMAGENET,
        feature_norm="none",
        description=description,
    )


register_tracker(
    "ostrack256", _binding("ostrack256", ostrack256, OSTRACK256_CONFIG, "OSTrack-256 (OSTrack-compatible; ViT-B/16)")
)
register_tracker(
    "ostrack384", _binding("ostrack384", ostrack384, OSTRACK384_CONFIG, "OSTrack-384 (OSTrack-compatible; ViT-B/16)")
)
register_tracker(
    "ostrack_tiny",
    _binding("ostrack_tiny", ostrack_tiny, TINY_CONFIG, "small one-stream OSTrack for tests and demos (ViT 128/4)"),
)
