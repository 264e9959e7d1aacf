"""Side branches: networks that see what the tracker cannot (transparency, depth, thermal, ...).

Built-ins register themselves here; ``fa.side_branches.list() / create(name, **kwargs)`` use them.
A side branch maps the tracker's images (B,3,H,W, tracker-normalised), the second sensor's aux channels
of the same crops, or both (its ``side_input``, see :mod:`.base`) to one feature map or a list, and
declares ``feature_info`` (channels, stride per output) so adapters size themselves.
"""

from . import camouflage, thermal  # noqa: F401  (register camouflage_tiny and thermal_tiny)
from .base import (
    AUX_SCALE,
    IMAGENET_MEAN,
    IMAGENET_STD,
    SIDE_INPUTS,
    FeatureInfo,
    SideBranch,
    aux_channels_of,
    feature_info_of,
    run_sides,
    side_dims,
    side_input_of,
)
from .depth import DepthLoadReport, DepthResNetBranch, DepthResNetConfig, load_depth_branch, load_depth_resnet_weights
from .module import ModuleSideBranch
from .onnx import OnnxSideBranch
from .trans2seg import (
    Trans2SegBranch,
    Trans2SegConfig,
    Trans2SegLoadReport,
    load_trans2seg,
    load_trans2seg_weights,
)
from .weights import BranchLoadReport, read_state_dict

__all__ = [
    "AUX_SCALE",
    "BranchLoadReport",
    "DepthLoadReport",
    "DepthResNetBranch",
    "DepthResNetConfig",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "FeatureInfo",
    "ModuleSideBranch",
    "OnnxSideBranch",
    "SIDE_INPUTS",
    "SideBranch",
    "Trans2SegBranch",
    "Trans2SegConfig",
    "Trans2SegLoadReport",
    "aux_channels_of",
    "feature_info_of",
    "load_depth_branch",
    "load_depth_resnet_weights",
    "load_trans2seg",
    "load_trans2seg_weights",
    "read_state_dict",
    "run_sides",
    "side_dims",
    "side_input_of",
]
