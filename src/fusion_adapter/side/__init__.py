"""Side branches: networks that see what the tracker cannot (transparency, depth, thermal, ...).

Built-ins register themselves here; ``fa.side_branches.list() / create(name, **kwargs)`` use them.
A side branch maps the tracker's images (B,3,H,W, tracker-normalised) to one feature map or a list,
and declares ``feature_info`` (channels, stride per output) so adapters size themselves.
"""

from .base import IMAGENET_MEAN, IMAGENET_STD, FeatureInfo, SideBranch, feature_info_of, run_sides, side_dims
from .module import ModuleSideBranch
from .onnx import OnnxSideBranch
from .trans2seg import (
    Trans2SegBranch,
    Trans2SegConfig,
    Trans2SegLoadReport,
    load_trans2seg,
    load_trans2seg_weights,
)

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "FeatureInfo",
    "ModuleSideBranch",
    "OnnxSideBranch",
    "SideBranch",
    "Trans2SegBranch",
    "Trans2SegConfig",
    "Trans2SegLoadReport",
    "feature_info_of",
    "load_trans2seg",
    "load_trans2seg_weights",
    "run_sides",
    "side_dims",
]
