"""Name -> factory registries with validation, wildcard listing and entry-point plugins.

`fa.trackers` holds `TrackerBinding`s (how to build a tracker network, where to hook it, what its
online tracker and training objective are); `fa.side_branches` holds factories of side-branch modules.
Built-ins register themselves when their package is imported; third-party packages add names through
the entry-point groups ``fusion_adapter.trackers`` and ``fusion_adapter.side_branches``.
"""

from __future__ import annotations

import builtins
import difflib
import fnmatch
import importlib
import re
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Generic, TypeVar

from torch import nn

from .spec import HookSpec

T = TypeVar("T")

_NAME_PATTERN = re.compile(r"^[a-z0-9][a-z0-9_.\-]*$")


@dataclass(frozen=True)
class TrackerBinding:
    """Everything the library needs to know about one tracker network, none of it tracker code.

    ``build_network(checkpoint=None, **kwargs)`` returns the frozen network (an nn.Module).
    ``hook_spec`` says where images enter and which features the adapter replaces; ``feature_dim`` and
    ``feature_stride`` describe those features so adapters size themselves. ``tracker_factory(net,
    **params)`` returns an online tracker with ``initialize(image, box)`` / ``track(image)``, and
    ``objective`` is the training objective the trainer calls; both are optional so that a user can
    register any module with a HookSpec alone.
    """

    hook_spec: HookSpec
    feature_dim: int
    feature_stride: int
    build_network: Callable[..., nn.Module]
    tracker_factory: Callable[..., Any] | None = None
    objective: Any | None = None
    crop_size: int | None = None
    search_area_factor: float | None = None
    description: str = ""
    defaults: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.hook_spec, HookSpec):
            raise TypeError(f"TrackerBinding.hook_spec must be a fa.HookSpec, got {type(self.hook_spec).__name__}")
        for name in ("feature_dim", "feature_stride"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"TrackerBinding.{name} must be a positive int, got {value!r}")
        if not callable(self.build_network):
            raise TypeError("TrackerBinding.build_network must be callable (it returns the network module)")


class Registry(Generic[T]):
    """A validated name -> entry mapping with wildcard listing, close-match errors and lazy plugins."""

    def __init__(
        self,
        kind: str,
        entry_point_group: str,
        builtins_module: str,
        validate: Callable[[str, Any], None],
        create: Callable[[T, dict[str, Any]], Any],
    ) -> None:
        self.kind = kind
        self.entry_point_group = entry_point_group
        self._builtins_module = builtins_module
        self._validate = validate
        self._create = create
        self._entries: dict[str, T] = {}
        self._lock = threading.RLock()
        self._loaded = False

    def register(self, name: str, entry: T | None = None, *, override: bool = False):
        """Register ``entry`` under ``name``; without ``entry`` it returns a decorator."""
        if entry is None:
            def decorator(obj: T) -> T:
                self.register(name, obj, override=override)
                return obj
            return decorator
        if not isinstance(name, str) or not _NAME_PATTERN.match(name):
            raise ValueError(
                f"invalid {self.kind} name {name!r}: use lower-case letters, digits, '_', '.', '-' "
                "(starting with a letter or digit)"
            )
        self._validate(name, entry)
        with self._lock:
            if name in self._entries and not override and self._entries[name] is not entry:
                raise ValueError(
                    f"{self.kind} {name!r} is already registered; pass override=True to replace it"
                )
            self._entries[name] = entry
        return entry

    def unregister(self, name: str) -> None:
        """Remove ``name`` (mainly for tests and interactive sessions)."""
        self._ensure_loaded()
        with self._lock:
            if name not in self._entries:
                raise KeyError(self._unknown_message(name))
            del self._entries[name]

    def list(self, pattern: str = "*") -> builtins.list[str]:
        """Registered names matching a shell-style wildcard, sorted."""
        self._ensure_loaded()
        with self._lock:
            return sorted(n for n in self._entries if fnmatch.fnmatchcase(n, pattern))

    def get(self, name: str) -> T:
        """The entry registered under ``name``; unknown names list the close matches."""
        self._ensure_loaded()
        with self._lock:
            if name not in self._entries:
                raise KeyError(self._unknown_message(name))
            return self._entries[name]

    def create(self, name: str, **kwargs: Any) -> Any:
        """Build the thing registered under ``name``."""
        return self._create(self.get(name), kwargs)

    def __contains__(self, name: object) -> bool:
        self._ensure_loaded()
        return name in self._entries

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.list()!r})"

    def _unknown_message(self, name: str) -> str:
        names = builtins.list(self._entries)
        close = difflib.get_close_matches(str(name), names, n=5, cutoff=0.4)
        hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        return f"unknown {self.kind} {name!r}{hint} Registered: {', '.join(sorted(names)) or 'none'}"

    def _ensure_loaded(self) -> None:
        if self._loaded:
            return
        with self._lock:
            if self._loaded:
                return
            self._loaded = True
            importlib.import_module(self._builtins_module)
            for ep in metadata.entry_points(group=self.entry_point_group):
                try:
                    self.register(ep.name, ep.load())
                except Exception as exc:  # a broken plugin must not break the library
                    warnings.warn(
                        f"fusion-adapter: plugin {ep.name!r} ({ep.value}) in entry-point group "
                        f"{self.entry_point_group!r} failed to load and was skipped: {exc}",
                        RuntimeWarning,
                        stacklevel=3,
                    )


def _validate_binding(name: str, entry: Any) -> None:
    if not isinstance(entry, TrackerBinding):
        raise TypeError(f"tracker {name!r}: expected a fa.TrackerBinding, got {type(entry).__name__}")


def _validate_side_factory(name: str, entry: Any) -> None:
    if not callable(entry):
        raise TypeError(f"side branch {name!r}: expected a callable that returns an nn.Module")


def _create_network(binding: TrackerBinding, kwargs: dict[str, Any]) -> nn.Module:
    return binding.build_network(**kwargs)


def _create_side(factory: Callable[..., nn.Module], kwargs: dict[str, Any]) -> nn.Module:
    module = factory(**kwargs)
    if not isinstance(module, nn.Module):
        raise TypeError(f"side-branch factory {factory!r} returned {type(module).__name__}, not an nn.Module")
    return module


TRACKERS: Registry[TrackerBinding] = Registry(
    "tracker", "fusion_adapter.trackers", "fusion_adapter.trackers", _validate_binding, _create_network
)
SIDE_BRANCHES: Registry[Callable[..., nn.Module]] = Registry(
    "side branch", "fusion_adapter.side_branches", "fusion_adapter.side", _validate_side_factory, _create_side
)


def register_tracker(name: str, binding: TrackerBinding | None = None, *, override: bool = False):
    """Register a tracker binding (also usable as a decorator on a function returning one)."""
    if binding is None:
        def decorator(make_binding):
            TRACKERS.register(name, make_binding() if callable(make_binding) else make_binding, override=override)
            return make_binding
        return decorator
    return TRACKERS.register(name, binding, override=override)


def register_side_branch(name: str, factory: Callable[..., nn.Module] | None = None, *, override: bool = False):
    """Register a side-branch factory (a callable returning an nn.Module); usable as a decorator."""
    return SIDE_BRANCHES.register(name, factory, override=override)


def resolve_binding(tracker: str | TrackerBinding) -> TrackerBinding:
    """A binding from its registered name, or the binding itself."""
    return tracker if isinstance(tracker, TrackerBinding) else TRACKERS.get(tracker)
