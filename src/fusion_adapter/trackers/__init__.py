"""Tracker bindings: ``fa.trackers.list() / get(name) / create(name, **kwargs)``.

Each family lives in its own folder (tomp/, dimp/, atom/) and registers its bindings on import.
"""

from __future__ import annotations

import importlib
from typing import Any

from torch import nn

from ..registry import TRACKERS, TrackerBinding

_FAMILIES = ("tomp", "dimp", "atom")


def list(pattern: str = "*") -> "builtins.list[str]":  # noqa: A001 - mirrors timm.list_models
    """Registered tracker names matching a wildcard, e.g. ``fa.trackers.list("tomp*")``."""
    return TRACKERS.list(pattern)


def get(name: str) -> TrackerBinding:
    """The binding registered under ``name``."""
    return TRACKERS.get(name)


def create(name: str, **kwargs: Any) -> nn.Module:
    """Build the tracker network (``checkpoint=PATH`` loads a pytracking checkpoint)."""
    return TRACKERS.create(name, **kwargs)


def _import_families() -> None:
    for family in _FAMILIES:
        try:
            importlib.import_module(f"{__name__}.{family}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{family}":
                raise


import builtins  # noqa: E402  (used in the annotation above, after ``list`` is shadowed)

_import_families()
