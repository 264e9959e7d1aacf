"""Tracker bindings: ``fa.trackers.list() / get(name) / create(name, **kwargs) / create_tracker(name)``.

Each family lives in its own folder (tomp/, dimp/, atom/, ostrack/) and registers its bindings; the registry
imports them on first use (``builtin.py``), so importing this name space loads no family. The contract a family
implements is ``fusion_adapter.binding`` (``TrackerBinding``, ``Objective``).
"""

from __future__ import annotations

import builtins
from collections.abc import Mapping
from typing import Any

from torch import nn

from ..errors import FusionAdapterError, OptionError
from ..registry import TRACKERS, TrackerBinding


def list(pattern: str = "*") -> builtins.list[str]:  # mirrors timm.list_models
    """Registered tracker names matching a wildcard, e.g. ``fa.trackers.list("tomp*")``."""
    return TRACKERS.list(pattern)


def get(name: str) -> TrackerBinding:
    """The binding registered under ``name``."""
    return TRACKERS.get(name)


def create(name: str, **kwargs: Any) -> nn.Module:
    """Build the tracker network (``checkpoint=PATH`` loads a pytracking checkpoint, ``pretrained=True`` the bundled
    weights, ``pretrained="TAG"`` an earlier bundled release of them, listed by
    ``fusion_adapter.weights.earlier_releases()``)."""
    return TRACKERS.create(name, **kwargs)


def create_tracker(name: str, *, params: Mapping[str, Any] | None = None, **network_kwargs: Any) -> Any:
    """The online tracker (``initialize`` / ``track``) of binding ``name``: its network built with
    ``network_kwargs`` (``checkpoint=PATH`` or ``pretrained=True``), its tracker with ``params`` (the family's
    tracker-parameter fields, e.g. ToMPTrackerParams').

    This is how to get a frozen tracker; a fused one is ``fused.online_tracker(**params)``, and toolkits take
    either through ``fa.integrations.online_tracker``. The tracker carries ``provenance`` (the binding's name,
    no adapter, the digest of the network's weights, float32), which results records keep, so results of a plain
    and a fused tracker, or of two releases of a network's weights, never mix.
    """
    from .. import precision as precisions
    from ..state_dict import network_digest

    binding = TRACKERS.get(name)
    if binding.tracker_factory is None:
        raise FusionAdapterError(f"tracker {name!r} has no online tracker to run; register one with tracker_factory=")
    try:
        net = TRACKERS.create(name, **network_kwargs)
    except OptionError as exc:
        raise OptionError(f"{exc} (the online tracker's parameters go in params={{...}})") from None
    tracker = binding.tracker_factory(net, **dict(params or {}))
    tracker.provenance = {
        "tracker": name, "adapter": None, "adapter_sha256": None, "network_sha256": network_digest(net),
        **precisions.record(precisions.FP32),
    }  # fmt: skip
    return tracker


def unregister(name: str) -> None:
    """Remove a registered binding (for tests and interactive sessions)."""
    TRACKERS.unregister(name)
