"""What every family's network builders share: configuration overrides, weights from a file or the package.

    net = build_configured(build_tomp, TINY_CONFIG, overrides, family="ToMP")
    weights = choose_weights("tomp_tiny", checkpoint, pretrained)
"""

from __future__ import annotations

import dataclasses
import difflib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from ..errors import FusionAdapterError, OptionError
from ..weights import bundled_weights

ConfigT = TypeVar("ConfigT")


def build_configured(
    build: Callable[[ConfigT], Any], base: ConfigT, overrides: dict[str, Any], family: str
) -> Any:
    """``build(base with overrides)``; an override that is no field of the configuration is an error naming them all."""
    valid = {f.name for f in dataclasses.fields(base)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        close = difflib.get_close_matches(unknown[0], [*valid, "checkpoint", "pretrained"], n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise OptionError(
            f"unknown {family} option(s) {unknown}{hint}; valid: checkpoint, pretrained and {sorted(valid)}"
        )
    return build(dataclasses.replace(base, **overrides))


def choose_weights(
    name: str, checkpoint: str | os.PathLike[str] | None, pretrained: bool | str
) -> str | os.PathLike[str] | Path | None:
    """The weights to load: ``checkpoint``, the package's bundled file for ``name`` (``pretrained=True``; a
    release tag such as ``"r1"`` picks an earlier release of it), or none."""
    if pretrained:
        if checkpoint is not None:
            raise FusionAdapterError("pass either pretrained=True or checkpoint=..., not both")
        return bundled_weights(name, None if pretrained is True else pretrained)
    return checkpoint
