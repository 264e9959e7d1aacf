"""HookSpec: where a tracker's images enter and where the features to fuse leave, by module path.

The hooked model (``fa.attach``) and the explicit export module (``FusedFeaturePath``) both read a
HookSpec through the functions here: :func:`resolve_submodule` for the paths, :func:`select_output`
and :func:`replace_output` for the entry of the feature module's output that is fused.
"""

from __future__ import annotations

import difflib
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from .errors import FusionAdapterError, UnknownNameError


@dataclass(frozen=True)
class HookSpec:
    """Dotted module paths of the two hook points of a tracker network.

    ``image_module``: a forward hook reads its first positional argument, the images (B,3,H,W).
    ``feature_module``: a forward hook replaces its output by the fused features; ``feature_key``
    selects the entry when that output is a dict (a key) or a tuple/list (an index).
    """

    image_module: str
    feature_module: str
    feature_key: str | int | None = None

    def __post_init__(self) -> None:
        for name in ("image_module", "feature_module"):
            value = getattr(self, name)
            if not isinstance(value, str):
                raise TypeError(f"HookSpec.{name} must be a dotted module path (str), got {value!r}")
        if self.feature_key is not None and not isinstance(self.feature_key, (str, int)):
            raise TypeError(f"HookSpec.feature_key must be a str, an int or None, got {self.feature_key!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> HookSpec:
        return cls(data["image_module"], data["feature_module"], data.get("feature_key"))


class UnknownSubmoduleError(UnknownNameError, AttributeError):
    """A dotted module path that names no submodule of the network."""


def resolve_submodule(net: nn.Module, path: str, role: str) -> nn.Module:
    """The submodule at dotted ``path`` ('' is ``net`` itself); an unknown path lists the close matches."""
    if path == "":
        return net
    try:
        return net.get_submodule(path)
    except AttributeError:
        names = [name for name, _ in net.named_modules() if name]
        close = difflib.get_close_matches(path, names, n=5, cutoff=0.5)
        hint = f"; close matches: {', '.join(close)}" if close else ""
        raise UnknownSubmoduleError(
            f"{role} {path!r} is not a submodule of {type(net).__name__}{hint}. "
            "Give the dotted path as net.named_modules() prints it"
        ) from None


def select_entry(output: Any, key: str | int | None, where: str, key_name: str) -> torch.Tensor:
    """The (B,C,h,w) tensor ``key`` picks out of a module's ``output`` (a tensor, or an entry of a
    dict/tuple/list; a one-entry dict needs no key); ``key_name`` is the setting an error tells to change."""
    if key is None:
        if isinstance(output, Mapping) and len(output) == 1:
            selected = next(iter(output.values()))
        elif isinstance(output, torch.Tensor):
            selected = output
        else:
            choices = f" (one of {list(output)})" if isinstance(output, Mapping) else ""
            raise FusionAdapterError(f"the {where} is a {type(output).__name__}; set {key_name} to the entry{choices}")
    elif isinstance(output, Mapping):
        if key not in output:
            raise UnknownNameError(f"{key_name}={key!r} is not in the {where}; its keys are {list(output)}")
        selected = output[key]
    elif isinstance(output, (list, tuple)):
        if not isinstance(key, int) or not -len(output) <= key < len(output):
            raise UnknownNameError(f"{key_name}={key!r} is not a valid index into the {where} (length {len(output)})")
        selected = output[key]
    else:
        raise FusionAdapterError(f"{key_name}={key!r} was given but the {where} is a {type(output).__name__}")
    if not isinstance(selected, torch.Tensor) or selected.dim() != 4:
        raise FusionAdapterError(f"the {where} (entry {key!r}) must be a (B,C,h,w) tensor")
    return selected


def select_output(output: Any, spec: HookSpec) -> torch.Tensor:
    """The features ``spec`` fuses out of its feature module's output."""
    return select_entry(output, spec.feature_key, f"output of {spec.feature_module!r}", "HookSpec.feature_key")


def replace_output(output: Any, spec: HookSpec, fused: torch.Tensor) -> Any:
    """``output`` with the entry :func:`select_output` reads replaced by ``fused`` (the rest kept as it is)."""
    if isinstance(output, torch.Tensor):
        return fused
    if isinstance(output, Mapping):
        key = spec.feature_key if spec.feature_key is not None else next(iter(output))
        replaced = OrderedDict(output) if isinstance(output, OrderedDict) else type(output)(output)
        replaced[key] = fused
        return replaced
    items = list(output)
    items[spec.feature_key] = fused
    return type(output)(*items) if hasattr(output, "_fields") else type(output)(items)
