"""What every family's online tracker sets up the same way, once: its parameters, its network and where it runs.

A family's tracker derives from :class:`FamilyTracker` and says, as class attributes, its parameter dataclass
(``params_class``), its name in messages (``family``), what its network must have (``network_attributes``) and
the class of that network's ``.config`` (``config_class``). The constructor then checks the parameter overrides,
puts the network in eval mode, finds the family's network also inside a wrapper (a ``FusedModel``, a DDP
``module``), and sets ``params``, ``net``, ``inner``, ``config``, ``aux_channels`` (what its side branches read
of stacked frames) and ``device``. The tracking itself (``initialize`` / ``track``) is the family's own.
"""

from __future__ import annotations

from dataclasses import fields, replace
from typing import Any, ClassVar

import torch
from torch import nn

from ...errors import OptionError
from .networks import inner_network

__all__ = ["FamilyTracker"]


class FamilyTracker:
    """The shared setup of a family's online tracker (see the module docstring)."""

    params_class: ClassVar[type]
    family: ClassVar[str]
    network_attributes: ClassVar[tuple[str, ...]]
    config_class: ClassVar[type | None] = None

    def __init__(self, net: nn.Module, params: Any = None, **overrides: Any) -> None:
        valid = [f.name for f in fields(self.params_class)]
        unknown = sorted(set(overrides) - set(valid))
        if unknown:
            raise OptionError(f"unknown {self.family} tracker parameter(s) {unknown}; valid: {valid}")
        self.params = replace(params if params is not None else self.params_class(), **overrides)
        self.net = net
        net.eval()  # tracking runs the network (and any attached adapter) in inference mode
        inner = inner_network(net, *self.network_attributes)
        if inner is None:
            needs = ", ".join("." + name for name in self.network_attributes)
            article = "an" if self.family[:1] in "AEIOU" else "a"
            raise OptionError(
                f"{type(net).__name__} is not {article} {self.family} network (it needs {needs}; build one with "
                "fa.trackers.create)"
            )
        self.inner = inner
        config = getattr(inner, "config", None)
        if config is None or (self.config_class is not None and not isinstance(config, self.config_class)):
            expected = self.config_class.__name__ if self.config_class is not None else "a"
            raise OptionError(f"the {self.family} network has no {expected} .config (build it with fa.trackers.create)")
        self.config = config
        self.aux_channels = int(getattr(net, "aux_channels", 0))
        first = next(iter(net.parameters()), None)
        default = first.device if first is not None else torch.device("cpu")
        self.device = torch.device(self.params.device) if self.params.device else default
