"""Finding a family's network inside what an online tracker or an objective is handed (the network itself or a
wrapper that keeps it as an attribute: a FusedModel's ``net``, a DDP ``module``)."""

from __future__ import annotations

from torch import nn

__all__ = ["WRAPPER_ATTRIBUTES", "inner_network"]

#: The attributes under which wrappers keep the network they wrap.
WRAPPER_ATTRIBUTES = ("model", "net", "module")


def inner_network(net: nn.Module, *required: str) -> nn.Module | None:
    """The module a wrapper keeps in one of :data:`WRAPPER_ATTRIBUTES`, else ``net`` itself: the first that has
    every attribute in ``required``; None when neither has them. The wrapped network comes first, so a wrapper
    whose attribute access falls through to it (a FusedModel) still gives the network itself."""
    for candidate in (*(getattr(net, name, None) for name in WRAPPER_ATTRIBUTES), net):
        if isinstance(candidate, nn.Module) and all(hasattr(candidate, name) for name in required):
            return candidate
    return None
