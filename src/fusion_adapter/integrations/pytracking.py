"""pytracking: run a fused network in pytracking's own trackers and evaluation, set up in a parameter file.

    # pytracking/parameter/tomp/tomp50_fused.py
    from pytracking.parameter.tomp.tomp50 import parameters as tomp50_parameters
    from fusion_adapter.integrations import pytracking as fa_pytracking

    def parameters():
        params = tomp50_parameters()
        params.net = fa_pytracking.fused(params.net, "runs/tomp50-trans2seg/adapter", tracker="tomp50")
        return params

Then ``python run_tracker.py tomp tomp50_fused --dataset_name otb`` or an experiment in
``run_experiment.py`` runs pytracking's unmodified ToMP tracker with the adapter in it.

Why the wrapper's ``load_network()``: pytracking hands its tracker a lazy ``NetWrapper`` whose ``.net``
exists only after ``tracker.initialize()``; every new tracker calls ``params.net.initialize()`` again,
which loads ``.net`` anew (dropping any hooks put on the old one), and the runner builds ``params`` per
sequence. :func:`fused` therefore makes the wrapper's ``load_network()`` attach the adapter to each
network it loads (detaching it from the one it replaces), and puts ``.net`` = the ``FusedModel``, in
eval mode, so that ``params.net.eval()`` reaches the adapter too. pytracking's ToMPnet has the module
names of the ``tomp50`` / ``tomp101`` bindings (``feature_extractor``, ``head.feature_extractor``), so
their HookSpec is the same and ``fa.attach(pytracking_net, adapter, side, tracker="tomp50")`` works on
pytracking's class as it is.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Any

from torch import nn

from ..errors import FusionAdapterError
from ..spec import HookSpec
from . import warn_if_tracked_in_training_mode

__all__ = ["FusedNetWrapper", "Fusion", "fused"]


class Fusion:
    """What a fused wrapper attaches to every network it loads: adapter, side branch(es) and hook points."""

    def __init__(
        self,
        adapter: Any,
        side: nn.Module | list[nn.Module] | None,
        tracker: str | None,
        spec: HookSpec | None,
        verify: bool,
    ) -> None:
        from ..adapter import FeatureFusionAdapter
        from ..checkpoint import load_adapter

        if isinstance(adapter, (str, os.PathLike)):
            self.directory: Path | None = Path(adapter)
            self.adapter, info = load_adapter(self.directory, verify=verify)
            self.records = info.sides
            tracker = tracker or info.tracker
            spec = spec if spec is not None or tracker is not None else info.hook_spec
        elif isinstance(adapter, FeatureFusionAdapter):
            self.directory, self.adapter, self.records = None, adapter, []
        else:
            raise FusionAdapterError(
                f"fused() takes an adapter directory (from fa.save_adapter or fusion-adapter train) or a "
                f"fa.FeatureFusionAdapter, got {type(adapter).__name__}"
            )
        if tracker is None and spec is None:
            raise FusionAdapterError(
                "fused() needs the hook points: pass tracker='tomp50' (or the binding the adapter was trained for) "
                "or spec=fa.HookSpec(...); this adapter records neither"
            )
        if side is None and not self.records:
            raise FusionAdapterError(
                "fused() needs the side branch: the adapter directory records none (or a FeatureFusionAdapter was "
                "given); pass side= (the module the adapter was trained with)"
            )
        self.side = side
        self.tracker = tracker if spec is None else None
        self.spec = spec
        self.current: Any = None

    def side_branches(self) -> nn.Module | list[nn.Module]:
        """The side branch(es), rebuilt from adapter.json the first time they are needed (then kept)."""
        if self.side is None:
            from ..checkpoint import _rebuild_side

            self.side = [_rebuild_side(record, self.directory or "the adapter") for record in self.records]
        return self.side

    def attach(self, net: nn.Module) -> Any:
        """Fuse the adapter into ``net`` (eval mode, side branch on the network's device); returns the FusedModel."""
        from ..attach import attach

        self.detach()
        side = self.side_branches()
        reference = next(net.parameters(), None)
        if reference is not None:
            for branch in side if isinstance(side, list) else [side]:
                branch.to(reference.device)
        if self.spec is not None:
            fused = attach(net, self.adapter, side, spec=self.spec)
        else:
            fused = attach(net, self.adapter, side, tracker=self.tracker)
        fused.eval()
        warn_if_tracked_in_training_mode(fused)
        self.current = fused
        return fused

    def detach(self) -> None:
        """Take the adapter out of the network it was last attached to (one being replaced by a reload)."""
        if self.current is not None:
            self.current.detach()
            self.current = None


class FusedNetWrapper:
    """Mixed into a pytracking network wrapper's class by :func:`fused`: ``load_network()`` loads, then fuses."""

    def load_network(self) -> None:
        """Load the network as the wrapper does, detach the adapter from the previous one, attach it to this one."""
        fusion: Fusion = self.__dict__["_fa_fusion"]
        fusion.detach()
        super().load_network()  # type: ignore[misc]
        net = self.__dict__.get("net")
        if not isinstance(net, nn.Module):
            raise FusionAdapterError(
                f"{type(self).__name__}.load_network() left .net = {type(net).__name__}, not a torch module; "
                "fused() needs a wrapper that loads its network into .net (pytracking's NetWrapper does)"
            )
        self.net = fusion.attach(net)

    @property
    def fused_model(self) -> Any:
        """The FusedModel of the network loaded last (None before the tracker's initialize())."""
        return self.__dict__["_fa_fusion"].current


@functools.cache
def _fused_class(base: type) -> type:
    """``base`` with :class:`FusedNetWrapper` in front (one class per wrapper class)."""
    return type(f"Fused{base.__name__}", (FusedNetWrapper, base), {"__module__": __name__})


def fused(
    net: Any,
    adapter: str | os.PathLike | Any,
    *,
    tracker: str | None = None,
    side: nn.Module | list[nn.Module] | None = None,
    spec: HookSpec | None = None,
    verify: bool = True,
) -> Any:
    """Make pytracking's network wrapper (``params.net``) fuse ``adapter`` into every network it loads.

    ``net`` is the wrapper a parameter file sets (``NetWithBackbone(net_path=..., use_gpu=...)``); it is
    returned, changed in place: its ``load_network()`` now attaches the adapter (loaded from a directory
    here, so a damaged checkpoint fails in the parameter file) to each network it loads, in eval mode,
    and detaches it from the network a reload replaces. ``tracker`` names the binding whose HookSpec to
    use (default: the one adapter.json records; ``tomp50`` for pytracking's ToMP-50), ``spec`` gives the
    hook points instead, ``side`` the side branch (default: rebuilt from adapter.json on first load).
    """
    if isinstance(net, nn.Module):
        raise FusionAdapterError(
            f"fused() takes pytracking's network wrapper, not the network ({type(net).__name__}); attach to a network "
            "with fa.attach(net, adapter, side, tracker=...)"
        )
    load = getattr(type(net), "load_network", None)
    if not callable(load):
        raise FusionAdapterError(
            f"fused() takes pytracking's network wrapper (params.net, e.g. NetWithBackbone(net_path=...)), whose "
            f"load_network() loads .net; a {type(net).__name__} has no load_network(). For a network you already "
            "hold, use fa.attach(net, adapter, side, tracker=...)"
        )
    fusion = Fusion(adapter, side, tracker, spec, verify)
    previous = net.__dict__.get("_fa_fusion")
    if previous is not None:
        previous.detach()
    if not isinstance(net, FusedNetWrapper):
        net.__class__ = _fused_class(type(net))
    net.__dict__["_fa_fusion"] = fusion
    loaded = net.__dict__.get("net")
    if isinstance(loaded, nn.Module):  # already initialised: fuse the network it holds now
        from ..attach import FusedModel

        net.net = fusion.attach(loaded.detach() if isinstance(loaded, FusedModel) else loaded)
    return net
