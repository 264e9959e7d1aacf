"""HookSpec: where a tracker's images enter and where the features to fuse leave, by module path.

The hooked model (``fa.attach``) and the explicit export module (``FusedFeaturePath``) both read a
HookSpec through the functions here: :func:`resolve_submodule` for the paths, :func:`select_input` /
:func:`replace_input` for the image input of the image module, :func:`select_output` and
:func:`replace_output` for the entry of the feature module's output that is fused.

Two-stream trackers (pytracking's) hand their backbone the images as its first argument and fuse a
(B, C, h, w) map. One-stream trackers (OSTrack and its forks) call one transformer on template and
search images together (``backbone(z=template, x=search)``) and return a token sequence whose search part
the head reads as a map: ``image_input`` names the input the side branches see, ``feature_tokens`` (a
:class:`TokenMap`) the tokens that form the map; the other tokens pass through untouched.
"""

from __future__ import annotations

import difflib
import functools
import inspect
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import nn

from .errors import FusionAdapterError, UnknownNameError


@dataclass(frozen=True)
class TokenMap:
    """The tokens of a (B, L, C) token sequence that form a (B, C, height, width) map, row-major, from ``start``
    on; a negative ``start`` counts from the end (``start=-256`` with 16 x 16: the last 256 tokens, OSTrack's search
    tokens after its template tokens, whatever the template size)."""

    start: int
    height: int
    width: int

    def __post_init__(self) -> None:
        for name in ("start", "height", "width"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise TypeError(f"TokenMap.{name} must be an int, got {value!r}")
        if self.height < 1 or self.width < 1:
            raise FusionAdapterError(f"TokenMap height and width must be >= 1, got {self.height} x {self.width}")

    @property
    def length(self) -> int:
        """Tokens in the map (height * width)."""
        return self.height * self.width

    def span(self, tokens: torch.Tensor, where: str = "the token sequence") -> slice:
        """The slice of dimension 1 of ``tokens`` (B, L, C) that holds the map; an error when L cannot hold it."""
        if tokens.dim() != 3:
            raise FusionAdapterError(
                f"{where} must be a (B, L, C) token sequence for HookSpec.feature_tokens, "
                f"got shape {tuple(tokens.shape)}"
            )
        count = tokens.shape[1]
        first = self.start + count if self.start < 0 else self.start
        if first < 0 or first + self.length > count:
            raise FusionAdapterError(
                f"{where} has {count} tokens, but HookSpec.feature_tokens reads {self.length} "
                f"({self.height} x {self.width}) from token {self.start}; set the TokenMap to the map the head reads"
            )
        return slice(first, first + self.length)

    def to_map(self, tokens: torch.Tensor, where: str = "the token sequence") -> torch.Tensor:
        """The map (B, C, height, width) of ``tokens`` (B, L, C)."""
        part = tokens[:, self.span(tokens, where)]
        return part.transpose(1, 2).reshape(part.shape[0], part.shape[2], self.height, self.width)

    def put_map(self, tokens: torch.Tensor, feature_map: torch.Tensor) -> torch.Tensor:
        """``tokens`` with the map's tokens replaced by ``feature_map`` (B, C, height, width), the rest as it is."""
        span = self.span(tokens)
        inserted = feature_map.flatten(2).transpose(1, 2).to(tokens.dtype)
        return torch.cat([tokens[:, : span.start], inserted, tokens[:, span.stop :]], dim=1)

    def to_dict(self) -> dict[str, int]:
        return {"start": self.start, "height": self.height, "width": self.width}


@dataclass(frozen=True)
class HookSpec:
    """Dotted module paths of the two hook points of a tracker network.

    ``image_module``: a forward hook reads the images (B,3,H,W) the side branches see: its first positional
    argument, or the input ``image_input`` names (a parameter name, passed by keyword or by position, or a
    positional index; ``(input, k)`` for entry k of a list of images passed there, SeqTrack's
    ``encoder(images_list)`` with the search image last: ``("images_list", -1)``). ``feature_module``: a forward
    hook replaces its output by the fused features; ``feature_key`` selects the entry when that output is a dict
    (a key) or a tuple/list (an index). The
    selected entry is a (B,C,h,w) map, or with ``feature_tokens`` (a :class:`TokenMap`, or a dict of its fields)
    a (B,L,C) token sequence of which those tokens are fused as a map and the others pass through.
    """

    image_module: str
    feature_module: str
    feature_key: str | int | None = None
    image_input: str | int | tuple[str | int, int] | None = None
    feature_tokens: TokenMap | None = None

    def __post_init__(self) -> None:
        for name in ("image_module", "feature_module"):
            value = getattr(self, name)
            if not isinstance(value, str):
                raise TypeError(f"HookSpec.{name} must be a dotted module path (str), got {value!r}")
        if isinstance(self.image_input, list):  # as JSON stores a pair
            object.__setattr__(self, "image_input", tuple(self.image_input))
        argument = self.image_input
        if isinstance(argument, tuple):
            if len(argument) != 2 or not isinstance(argument[1], int) or isinstance(argument[1], bool):
                raise TypeError(f"HookSpec.image_input as a pair is (input, list index), got {self.image_input!r}")
            argument = argument[0]
        for name, value in (("feature_key", self.feature_key), ("image_input", argument)):
            if value is not None and (not isinstance(value, (str, int)) or isinstance(value, bool)):
                raise TypeError(f"HookSpec.{name} must be a str, an int or None, got {value!r}")
        if isinstance(argument, int) and argument < 0:
            raise FusionAdapterError(f"HookSpec.image_input must be a positional index >= 0, got {self.image_input}")
        if isinstance(self.feature_tokens, Mapping):
            object.__setattr__(self, "feature_tokens", TokenMap(**self.feature_tokens))
        if self.feature_tokens is not None and not isinstance(self.feature_tokens, TokenMap):
            raise TypeError(f"HookSpec.feature_tokens must be a fa.TokenMap or None, got {self.feature_tokens!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain data (adapter.json); the one-stream fields appear only when set, so two-stream specs keep the
        three keys they always had."""
        data: dict[str, Any] = {"image_module": self.image_module, "feature_module": self.feature_module,
                                "feature_key": self.feature_key}  # fmt: skip
        if self.image_input is not None:
            data["image_input"] = list(self.image_input) if isinstance(self.image_input, tuple) else self.image_input
        if self.feature_tokens is not None:
            data["feature_tokens"] = self.feature_tokens.to_dict()
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> HookSpec:
        """The spec :meth:`to_dict` wrote; keys it does not know (a later release's) are ignored."""
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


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


def _parameters(module: nn.Module) -> tuple[list[str], bool, bool]:
    """(positional parameter names of ``module.forward``, whether it takes *args, whether it takes **kwargs)."""
    return _signature_of(type(module).forward)


@functools.lru_cache(maxsize=256)
def _signature_of(forward: Any) -> tuple[list[str], bool, bool]:
    try:
        parameters = list(inspect.signature(forward).parameters.values())[1:]  # without self
    except (TypeError, ValueError):
        return [], True, True
    kinds = inspect.Parameter
    positional = [p.name for p in parameters if p.kind in (kinds.POSITIONAL_ONLY, kinds.POSITIONAL_OR_KEYWORD)]
    return (
        positional,
        any(p.kind is kinds.VAR_POSITIONAL for p in parameters),
        any(p.kind is kinds.VAR_KEYWORD for p in parameters),
    )


ImageInput = str | int | tuple[str | int, int] | None


def describe_input(which: ImageInput) -> str:
    """How an error names the image input ``which`` (HookSpec.image_input)."""
    if which is None:
        return "its first positional argument"
    if isinstance(which, tuple):
        return f"entry {which[1]} of {describe_input(which[0])}"
    return f"its argument {which!r}" if isinstance(which, str) else f"its positional argument {which}"


def check_input(module: nn.Module, which: ImageInput, path: str) -> None:
    """Refuse an ``image_input`` that ``module.forward`` cannot take, listing the parameters it has."""
    if isinstance(which, tuple):
        which = which[0]
    if which is None:
        return
    positional, var_args, var_kwargs = _parameters(module)
    if isinstance(which, str) and (which in positional or var_kwargs):
        return
    if isinstance(which, int) and (which < len(positional) or var_args):
        return
    raise UnknownNameError(
        f"HookSpec.image_input={which!r}: {type(module).__name__}.forward at {path!r} takes no such input "
        f"(its parameters: {', '.join(positional) or 'none'}); name the parameter that receives the images"
    )


def _position(module: nn.Module, which: str | int | None) -> int | None:
    """The positional index of input ``which`` (None: not a positional parameter)."""
    if which is None:
        return 0
    if isinstance(which, int):
        return which
    positional = _parameters(module)[0]
    return positional.index(which) if which in positional else None


def select_input(module: nn.Module, args: tuple, kwargs: Mapping[str, Any], which: ImageInput) -> Any:
    """The argument of the call ``module(*args, **kwargs)`` that ``which`` names (HookSpec.image_input; None: the
    first positional one), or None when the call does not pass it."""
    if isinstance(which, tuple):
        images = select_input(module, args, kwargs, which[0])
        fits = isinstance(images, (list, tuple)) and -len(images) <= which[1] < len(images)
        return images[which[1]] if fits else None
    if isinstance(which, str) and which in kwargs:
        return kwargs[which]
    position = _position(module, which)
    return args[position] if position is not None and position < len(args) else None


def replace_input(
    module: nn.Module, args: tuple, kwargs: dict[str, Any], which: ImageInput, value: Any
) -> tuple[tuple, dict[str, Any]]:
    """``(args, kwargs)`` of the call with the input :func:`select_input` reads replaced by ``value``."""
    if isinstance(which, tuple):
        images = list(select_input(module, args, kwargs, which[0]))
        images[which[1]] = value
        return replace_input(module, args, kwargs, which[0], images)
    if isinstance(which, str) and which in kwargs:
        return args, {**kwargs, which: value}
    position = _position(module, which)
    if position is None or position >= len(args):
        raise FusionAdapterError(f"the call passes no {describe_input(which)} to replace")
    return (*args[:position], value, *args[position + 1 :]), kwargs


def call_with_input(module: nn.Module, which: ImageInput, value: Any, others: Mapping[str, Any]) -> Any:
    """``module.forward`` (no hooks) with ``value`` as its input ``which`` and ``others`` as keyword arguments."""
    if isinstance(which, tuple):
        raise FusionAdapterError(
            f"HookSpec.image_input={which!r}: an explicit path passes the images as an argument of their own, not as "
            "an entry of a list; export a module whose forward takes the search image"
        )
    if isinstance(which, str):
        return module.forward(**{which: value}, **others)
    position = _position(module, which)
    if position:
        raise FusionAdapterError(
            f"HookSpec.image_input={which!r}: an explicit path passes the images by keyword; give the parameter's name"
        )
    return module.forward(value, **others)


def select_entry(
    output: Any, key: str | int | None, where: str, key_name: str, tokens: bool = False
) -> torch.Tensor:
    """The (B,C,h,w) tensor (with ``tokens``, the (B,L,C) token sequence) ``key`` picks out of a module's ``output``
    (a tensor, or an entry of a dict/tuple/list; a one-entry dict needs no key); ``key_name`` is the setting an
    error tells to change."""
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
    shape = "a (B,L,C) token sequence" if tokens else "a (B,C,h,w) tensor"
    if not isinstance(selected, torch.Tensor) or selected.dim() != (3 if tokens else 4):
        found = f"shape {tuple(selected.shape)}" if isinstance(selected, torch.Tensor) else type(selected).__name__
        hint = "" if tokens or not isinstance(selected, torch.Tensor) or selected.dim() != 3 else (
            "; for a token sequence set HookSpec.feature_tokens to the tokens that form the map"
        )
        raise FusionAdapterError(f"the {where} (entry {key!r}) must be {shape}, got {found}{hint}")
    return selected


def _feature_entry(output: Any, spec: HookSpec) -> torch.Tensor:
    return select_entry(
        output, spec.feature_key, f"output of {spec.feature_module!r}", "HookSpec.feature_key",
        tokens=spec.feature_tokens is not None,
    )  # fmt: skip


def select_output(output: Any, spec: HookSpec) -> torch.Tensor:
    """The (B,C,h,w) features ``spec`` fuses out of its feature module's output (a token sequence's map part with
    ``feature_tokens``)."""
    entry = _feature_entry(output, spec)
    if spec.feature_tokens is None:
        return entry
    return spec.feature_tokens.to_map(entry, f"the output of {spec.feature_module!r}")


def fused_entry(output: Any, spec: HookSpec, fused: torch.Tensor) -> torch.Tensor:
    """The entry of ``output`` that :func:`select_output` reads, as it is with ``fused`` in it: the fused map, or
    the token sequence with the map's tokens replaced by it."""
    if spec.feature_tokens is None:
        return fused
    return spec.feature_tokens.put_map(_feature_entry(output, spec), fused)


def replace_output(output: Any, spec: HookSpec, fused: torch.Tensor) -> Any:
    """``output`` with the entry :func:`select_output` reads replaced by ``fused`` (the rest kept as it is)."""
    fused = fused_entry(output, spec, fused)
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
