"""Tracker bindings: ``fa.trackers.list() / get(name) / create(name, **kwargs)``.

Each family lives in its own folder (tomp/, ...) and registers its bindings when imported here;
the contract a family implements is ``fusion_adapter.binding`` (``TrackerBinding``, ``Objective``).
"""

from __future__ import annotations

import builtins
from typing import Any

from torch import nn

from ..errors import FusionAdapterError
from ..registry import TRACKERS, TrackerBinding


def list(pattern: str = "*") -> builtins.list[str]:  # mirrors timm.list_models
    """Registered tracker names matching a wildcard, e.g. ``fa.trackers.list("tomp*")``."""
    return TRACKERS.list(pattern)


def get(name: str) -> TrackerBinding:
    """The binding registered under ``name``."""
    return TRACKERS.get(name)


def create(name: str, **kwargs: Any) -> nn.Module:
    """Build the tracker network (``checkpoint=PATH`` loads a pytracking checkpoint)."""
    return TRACKERS.create(name, **kwargs)


def create_tracker(name: str, **network_kwargs: Any) -> Any:
    """The online tracker (``initialize`` / ``track``) of binding ``name``, its network built with network_kwargs.

    It carries ``provenance`` (the binding's name, no adapter, float32), which results records keep, so that
    results of a plain tracker and of a fused one never mix in a folder.
    """
    from .. import precision as precisions

    binding = TRACKERS.get(name)
    if binding.tracker_factory is None:
        raise FusionAdapterError(f"tracker {name!r} has no online tracker to run; register one with tracker_factory=")
    tracker = binding.tracker_factory(TRACKERS.create(name, **network_kwargs))
    tracker.provenance = {"tracker": name, "adapter": None, "adapter_sha256": None, **precisions.record(precisions.FP32)}
    return tracker


def unregister(name: str) -> None:
    """Remove a registered binding (for tests and interactive sessions)."""
    TRACKERS.unregister(name)
