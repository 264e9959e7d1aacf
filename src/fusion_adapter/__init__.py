"""fusion-adapter: trainable fusion adapters between a frozen tracker's backbone and head.

    import fusion_adapter as fa
    net = fa.trackers.create("tomp50", checkpoint="tomp50.pth.tar")
    side = fa.side_branches.create("trans2seg_tiny")
    adapter = fa.FeatureFusionAdapter(main_dim=256, side_dims=(256,))
    fused = fa.attach(net, adapter, side, tracker="tomp50")
"""

from __future__ import annotations

import importlib
from typing import Any

from . import side_branches, trackers
from ._version import __version__
from .adapter import AdapterConfig, FeatureFusionAdapter
from .attach import FusedModel, attach
from .binding import (
    IMAGENET,
    CropSettings,
    ImageNormalization,
    Objective,
    TrackerBinding,
)
from .checkpoint import AdapterInfo, load_adapter, load_fused, save_adapter
from .errors import FusionAdapterError
from .registry import register_side_branch, register_tracker
from .spec import HookSpec, TokenMap

_LAZY_ATTRIBUTES = {
    "export_onnx": ("fusion_adapter.export", "export_onnx"),
    "TwoStepTrainer": ("fusion_adapter.train", "TwoStepTrainer"),
}
_LAZY_MODULES = ("data", "eval", "train", "side", "export", "integrations")

__all__ = [
    "IMAGENET",
    "AdapterConfig",
    "AdapterInfo",
    "CropSettings",
    "FeatureFusionAdapter",
    "FusedModel",
    "FusionAdapterError",
    "HookSpec",
    "ImageNormalization",
    "Objective",
    "TokenMap",
    "TrackerBinding",
    "__version__",
    "attach",
    "load_adapter",
    "load_fused",
    "register_side_branch",
    "register_tracker",
    "save_adapter",
    "side_branches",
    "trackers",
    *_LAZY_ATTRIBUTES,
    *_LAZY_MODULES,
]


def __getattr__(name: str) -> Any:
    """Import heavier parts (datasets, evaluation, training, export) only when first used."""
    if name in _LAZY_ATTRIBUTES:
        module_name, attribute = _LAZY_ATTRIBUTES[name]
        return getattr(importlib.import_module(module_name), attribute)
    if name in _LAZY_MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'fusion_adapter' has no attribute {name!r}")
