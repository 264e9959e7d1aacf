"""Side branches by name: ``fa.side_branches.list() / get(name) / create(name, **kwargs)``, as ``fa.trackers`` does
for tracker bindings.

The built-in branches (``fusion_adapter.side``: Trans2Seg, the depth and thermal ResNets, camouflage, ONNX and
module wrappers) register on first use; third-party packages add names through the entry-point group
``fusion_adapter.side_branches``. A branch made by :func:`create` carries ``side_branch_spec`` (its name and
settings), which a save records so that ``fa.load_fused`` rebuilds the same branch.
"""

from __future__ import annotations

import builtins
from collections.abc import Callable
from typing import Any

from torch import nn

from .registry import SIDE_BRANCHES


def list(pattern: str = "*") -> builtins.list[str]:  # mirrors timm.list_models
    """Registered side-branch names matching a wildcard, e.g. ``fa.side_branches.list("depth*")``."""
    return SIDE_BRANCHES.list(pattern)


def get(name: str) -> Callable[..., nn.Module]:
    """The factory registered under ``name``."""
    return SIDE_BRANCHES.get(name)


def create(name: str, **kwargs: Any) -> nn.Module:
    """Build the side branch ``name`` (``pretrained=True`` for the bundled weights, ``checkpoint=PATH`` for yours)."""
    return SIDE_BRANCHES.create(name, **kwargs)


def unregister(name: str) -> None:
    """Remove a registered side branch (for tests and interactive sessions)."""
    SIDE_BRANCHES.unregister(name)
