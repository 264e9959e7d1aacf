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
import inspect
import json
import os
import re
import threading
import warnings
from collections.abc import Callable
from importlib import metadata
from typing import Any, Generic, TypeVar

from torch import nn

from .binding import TrackerBinding
from .errors import FusionAdapterError, OptionError, UnknownNameError

T = TypeVar("T")

_NAME_PATTERN = re.compile(r"^[a-z0-9][a-z0-9_.\-]*$")
_REFUSED_KEYWORD = re.compile(r"unexpected keyword argument '([^']*)'")


class Registry(Generic[T]):
    """A validated name -> entry mapping with wildcard listing, close-match errors and lazy plugins."""

    def __init__(
        self,
        kind: str,
        entry_point_group: str,
        builtins_module: str,
        validate: Callable[[str, Any], None],
        create: Callable[[str, T, dict[str, Any]], Any],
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
            raise FusionAdapterError(
                f"invalid {self.kind} name {name!r}: use lower-case letters, digits, '_', '.', '-' "
                "(starting with a letter or digit)"
            )
        self._validate(name, entry)
        with self._lock:
            if name in self._entries and not override and self._entries[name] is not entry:
                raise FusionAdapterError(
                    f"{self.kind} {name!r} is already registered; pass override=True to replace it"
                )
            self._entries[name] = entry
        return entry

    def unregister(self, name: str) -> None:
        """Remove ``name`` (mainly for tests and interactive sessions)."""
        self._ensure_loaded()
        with self._lock:
            if name not in self._entries:
                raise UnknownNameError(self._unknown_message(name))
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
                raise UnknownNameError(self._unknown_message(name))
            return self._entries[name]

    def create(self, name: str, **kwargs: Any) -> Any:
        """Build the thing registered under ``name``; options its factory does not take are an
        :class:`~fusion_adapter.errors.OptionError` naming the entry and its options."""
        entry = self.get(name)
        factory = getattr(entry, "build_network", entry)
        unknown = _unknown_options(factory, kwargs)
        if unknown:
            raise self._option_error(name, factory, unknown)
        try:
            return self._create(name, entry, kwargs)
        except OptionError:
            raise
        except TypeError as exc:  # a factory that forwards **kwargs: its callee names the option it does not take
            refused = _REFUSED_KEYWORD.search(str(exc))
            if refused is None or refused.group(1) not in kwargs:
                raise
            raise self._option_error(name, factory, [refused.group(1)], callee=str(exc).split("(")[0]) from None

    def _option_error(self, name: str, factory: Callable[..., Any], unknown: list[str], callee: str = "") -> OptionError:
        valid = _option_names(factory)
        close = difflib.get_close_matches(unknown[0], valid, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        more = f", and those of {callee}" if callee else ""
        return OptionError(
            f"{self.kind} {name!r} takes no option {', '.join(map(repr, unknown))}{hint}; its options: "
            f"{', '.join(valid) or 'none'}{more}"
        )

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


def _option_names(factory: Callable[..., Any]) -> list[str]:
    """The keyword options a factory names in its signature (a class: its ``__init__``'s)."""
    try:
        parameters = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):
        return []
    return [p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]


def _unknown_options(factory: Callable[..., Any], kwargs: dict[str, Any]) -> list[str]:
    """Options a factory cannot take: none when it takes ``**kwargs`` (it checks them itself) or has no signature."""
    try:
        parameters = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):
        return []
    if any(p.kind is p.VAR_KEYWORD for p in parameters):
        return []
    return sorted(set(kwargs) - set(_option_names(factory)))


def _validate_binding(name: str, entry: Any) -> None:
    if not isinstance(entry, TrackerBinding):
        raise TypeError(f"tracker {name!r}: expected a fa.TrackerBinding, got {type(entry).__name__}")


def _validate_side_factory(name: str, entry: Any) -> None:
    if not callable(entry):
        raise TypeError(f"side branch {name!r}: expected a callable that returns an nn.Module")


def _create_network(name: str, binding: TrackerBinding, kwargs: dict[str, Any]) -> nn.Module:
    return binding.build_network(**kwargs)


def _path_text(value: Any) -> str:
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"{type(value).__name__} is not JSON data")


def _json_ready(kwargs: dict[str, Any]) -> dict[str, Any] | None:
    """``kwargs`` as plain JSON data (paths become strings), or None when they hold objects (a module, ...)."""
    try:
        return json.loads(json.dumps(kwargs, default=_path_text))
    except (TypeError, ValueError):
        return None


def _create_side(name: str, factory: Callable[..., nn.Module], kwargs: dict[str, Any]) -> nn.Module:
    """Build a side branch and stamp it with how it was built (``side_branch_spec``: name and settings), so
    that ``fa.save_adapter(side=branch)`` records it and ``fa.load_fused`` rebuilds the same branch."""
    module = factory(**kwargs)
    if not isinstance(module, nn.Module):
        raise TypeError(f"side-branch factory {factory!r} returned {type(module).__name__}, not an nn.Module")
    module.side_branch_spec = {"name": name, "config": _json_ready(kwargs)}
    return module


def tracker_registry(builtins_module: str = "fusion_adapter.trackers.builtin") -> Registry[TrackerBinding]:
    """A registry of tracker bindings (``fa.trackers`` is the one with the built-in families)."""
    return Registry("tracker", "fusion_adapter.trackers", builtins_module, _validate_binding, _create_network)


def side_branch_registry(builtins_module: str = "fusion_adapter.side") -> Registry[Callable[..., nn.Module]]:
    """A registry of side-branch factories (``fa.side_branches`` is the one with the built-ins)."""
    return Registry(
        "side branch", "fusion_adapter.side_branches", builtins_module, _validate_side_factory, _create_side
    )


TRACKERS = tracker_registry()
SIDE_BRANCHES = side_branch_registry()


def register_tracker(
    name: str, binding: TrackerBinding | None = None, *, override: bool = False, **binding_fields: Any
):
    """Register a tracker binding: ``register_tracker(name, binding)``, or as a decorator on the network
    builder, ``@register_tracker(name, hook_spec=..., feature_dim=..., feature_stride=...)``, which builds
    the binding around the decorated function and returns the function unchanged (as
    :func:`register_side_branch` does with a side-branch factory)."""
    if binding is not None:
        if binding_fields:
            raise TypeError("give either a TrackerBinding or its fields (as a decorator), not both")
        return TRACKERS.register(name, binding, override=override)
    if not binding_fields:
        raise TypeError(
            "register_tracker(name) as a decorator needs the binding's fields: @register_tracker(name, "
            "hook_spec=fa.HookSpec(...), feature_dim=C, feature_stride=S) on the network builder"
        )

    def decorator(build_network: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
        TRACKERS.register(name, TrackerBinding(build_network=build_network, **binding_fields), override=override)
        return build_network

    return decorator


def register_side_branch(name: str, factory: Callable[..., nn.Module] | None = None, *, override: bool = False):
    """Register a side-branch factory (a callable returning an nn.Module); as a decorator
    (``@register_side_branch(name)``) it registers the decorated factory and returns it unchanged."""
    return SIDE_BRANCHES.register(name, factory, override=override)


def resolve_binding(tracker: str | TrackerBinding) -> TrackerBinding:
    """A binding from its registered name, or the binding itself."""
    return tracker if isinstance(tracker, TrackerBinding) else TRACKERS.get(tracker)
