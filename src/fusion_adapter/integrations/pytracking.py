"""pytracking: run a fused network in pytracking's own trackers and evaluation, set up in a parameter file.

    # pytracking/parameter/tomp/tomp50_fused.py
    from pytracking.parameter.tomp.tomp50 import parameters as tomp50_parameters
    from fusion_adapter.integrations import pytracking as fa_pytracking

    def parameters():
        params = tomp50_parameters()
        params.net = fa_pytracking.fused(params.net, "runs/tomp50-trans2seg/adapter", tracker="tomp50")
        return params

Then ``python run_tracker.py tomp tomp50_fused --dataset_name otb`` or an experiment in
``run_experiment.py`` runs pytracking's unmodified ToMP tracker with the adapter in it; ``enabled=False``
in a second parameter file runs the very same network (loaded and checked the same way) without it.

The wrapper loads the network itself. pytracking's own ``load_network`` unpickles the checkpoint, which
pickles an ``ltr.admin.model_constructor.NetConstructor``: torch >= 2.6 refuses that by default
(``UnpicklingError: Weights only load failed``). Here the checkpoint is read weights-only with inert
stand-ins (:mod:`fusion_adapter.trackers.pytracking_checkpoint`); the constructor's recorded builder
(``fun_module``, ``fun_name`` and its arguments, plain data) is looked up in the user's pytracking checkout,
called, and the weights load strictly. Nothing from the file is run, and no ``ltr/admin/local.py`` is needed
for an absolute ``net_path`` (a relative one is tried against the working folder, then pytracking's
``network_path`` setting).

pytracking hands its tracker a lazy ``NetWrapper`` whose ``.net`` exists only after ``tracker.initialize()``;
every new tracker calls ``params.net.initialize()`` again, which loads ``.net`` anew, and the runner builds
``params`` per sequence. :func:`fused` therefore makes the wrapper's ``load_network()`` fuse each network it
loads through :func:`fa.load_fused <fusion_adapter.load_fused>` (so the frozen network is checked against
the one the adapter was trained with, and an end-to-end run's fine-tuned modules are in place), detaching
the adapter from the network it replaces, and puts ``.net`` = the ``FusedModel``, in eval mode.
"""

from __future__ import annotations

import functools
import importlib
import os
from pathlib import Path
from typing import Any

from torch import nn

from ..errors import FusionAdapterError, MissingFileError
from ..spec import HookSpec
from . import warn_if_tracked_in_training_mode

__all__ = ["FusedNetWrapper", "Fusion", "fused", "load_network"]


def _checkpoint_path(net_path: str | os.PathLike) -> Path:
    """``net_path`` as a file: as given, else under pytracking's ``network_path`` setting (when it imports)."""
    path = Path(net_path)
    if path.is_file():
        return path
    searched = [str(path.resolve())]
    try:
        from pytracking.evaluation.environment import env_settings  # the user's checkout, if set up

        candidate = Path(env_settings().network_path) / path
        searched.append(str(candidate))
        if candidate.is_file():
            return candidate
    except Exception:  # no pytracking, or no local.py: only the path as given counts
        pass
    raise MissingFileError(
        f"the network checkpoint {os.fspath(net_path)!r} was not found (looked at {', '.join(searched)}); give "
        "net_path as an absolute path in the parameter file"
    )


def load_network(net_path: str | os.PathLike) -> nn.Module:
    """pytracking's network from its ``.pth.tar`` without unpickling code: the weights-only checkpoint's
    ``constructor`` names the builder in the user's pytracking checkout, which builds the network; its weights
    then load strictly."""
    from ..state_dict import CheckpointError, load_state_dict_strict
    from ..trackers.pytracking_checkpoint import InertObject, load_pytracking_checkpoint, load_pytracking_state_dict

    path = _checkpoint_path(net_path)
    checkpoint = load_pytracking_checkpoint(path)
    constructor = checkpoint.get("constructor") if isinstance(checkpoint, dict) else None
    state = getattr(constructor, "state", None) if isinstance(constructor, InertObject) else None
    if not isinstance(state, dict) or not {"fun_name", "fun_module"} <= set(state):
        raise CheckpointError(
            f"{path} records no network constructor (pytracking's NetConstructor under 'constructor'), so the network "
            "class is unknown; build the network yourself and use fa.load_fused(adapter_dir, net=net)"
        )
    args, kwds = state.get("args", ()), state.get("kwds", {})
    foreign = [repr(v) for v in (*args, *kwds.values()) if isinstance(v, InertObject)]
    if foreign:
        raise CheckpointError(f"{path}: the constructor's arguments hold pickled objects ({foreign[0]}), not plain data")
    try:
        builder = getattr(importlib.import_module(state["fun_module"]), state["fun_name"])
    except (ImportError, AttributeError) as exc:
        raise FusionAdapterError(
            f"{path} is built by {state['fun_module']}.{state['fun_name']}, which does not import here ({exc}); run "
            "from your pytracking checkout (its folder on sys.path), as run_tracker.py does"
        ) from None
    net = builder(*args, **kwds)
    load_state_dict_strict(net, load_pytracking_state_dict(path), source=f"pytracking checkpoint {path}")
    return net


class Fusion:
    """What a fused wrapper does with every network it loads: :func:`fa.load_fused` with the adapter folder (or
    ``fa.attach`` with an adapter object), or, with ``enabled=False``, the same loading and checks without hooks."""

    def __init__(
        self,
        adapter: Any,
        side: nn.Module | list[nn.Module] | None,
        tracker: str | None,
        spec: HookSpec | None,
        verify: bool,
        enabled: bool,
    ) -> None:
        from ..adapter import FeatureFusionAdapter
        from ..checkpoint import read_adapter_info, rebuild_side

        self.verify, self.enabled, self.spec = verify, enabled, spec
        if isinstance(adapter, (str, os.PathLike)):
            self.directory: Path | None = Path(adapter)
            info = read_adapter_info(self.directory)  # a damaged folder fails in the parameter file
            if tracker is not None and info.tracker is not None and tracker != info.tracker:
                raise FusionAdapterError(
                    f"{self.directory} holds an adapter for tracker {info.tracker!r}, not {tracker!r}; "
                    "leave tracker= out (it is recorded) or use the adapter made for this tracker"
                )
            self.adapter = None
            self.tracker = tracker or info.tracker
            if side is None and not info.sides:
                raise FusionAdapterError(f"{self.directory} records no side branch; pass side= to fused()")
            if side is None:
                side = [rebuild_side(record, self.directory) for record in info.sides]
            if self.tracker is None and spec is None and info.hook_spec is None:
                raise FusionAdapterError(f"fused() needs the hook points: {self.directory} records none; pass spec=")
        elif isinstance(adapter, FeatureFusionAdapter):
            self.directory, self.adapter, self.tracker = None, adapter, tracker
            if tracker is None and spec is None:
                raise FusionAdapterError(
                    "fused() needs the hook points: pass tracker='tomp50' (or the binding the adapter was trained "
                    "for) or spec=fa.HookSpec(...)"
                )
            if side is None:
                raise FusionAdapterError(
                    "fused() needs the side branch: a FeatureFusionAdapter was given; pass side= (the module the "
                    "adapter was trained with)"
                )
        else:
            raise FusionAdapterError(
                f"fused() takes an adapter directory (from FusedModel.save or fusion-adapter train) or a "
                f"fa.FeatureFusionAdapter, got {type(adapter).__name__}"
            )
        self.side = side
        self.current: Any = None

    def attach(self, net: nn.Module) -> Any:
        """Fuse the adapter into ``net`` (eval mode, side branch on the network's device); returns the FusedModel,
        or ``net`` itself, checked, when fusion is not enabled."""
        from ..attach import attach
        from ..checkpoint import load_fused

        self.detach()
        reference = next(net.parameters(), None)
        for branch in self.side if isinstance(self.side, list) else [self.side]:
            if reference is not None:
                branch.to(reference.device)
        if self.directory is not None:
            fused = load_fused(self.directory, net=net, side=self.side, verify=self.verify)
        elif self.spec is not None:
            fused = attach(net, self.adapter, self.side, spec=self.spec)
        else:
            fused = attach(net, self.adapter, self.side, tracker=self.tracker)
        if not self.enabled:
            return fused.detach().eval()  # loaded and checked as the fused network is, without its hooks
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
    """Mixed into a pytracking network wrapper's class by :func:`fused`: ``load_network()`` loads weights-only,
    then fuses."""

    def load_network(self) -> None:
        """Load the network from ``net_path`` (weights only), detach the adapter from the previous one, fuse this
        one, and put it on the wrapper's device as pytracking's wrapper does (``use_gpu``)."""
        import torch

        fusion: Fusion = self.__dict__["_fa_fusion"]
        fusion.detach()
        if getattr(self, "use_gpu", False) and not torch.cuda.is_available():
            raise FusionAdapterError(
                "the parameter file's network wrapper has use_gpu=True but CUDA is not available here; set "
                "params.use_gpu = False and create the wrapper with use_gpu=False"
            )
        net = load_network(self.net_path)
        if getattr(self, "use_gpu", False):
            net = net.cuda()
        self.net = fusion.attach(net.eval())

    @property
    def fused_model(self) -> Any:
        """The FusedModel of the network loaded last (None before the tracker's initialize(), or when not enabled)."""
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
    enabled: bool = True,
) -> Any:
    """Make pytracking's network wrapper (``params.net``) fuse ``adapter`` into every network it loads.

    ``net`` is the wrapper a parameter file sets (``NetWithBackbone(net_path=..., use_gpu=...)``); it is
    returned, changed in place: its ``load_network()`` now loads the checkpoint weights-only and fuses it
    through ``fa.load_fused`` (the adapter directory is checked here, so a damaged one fails in the parameter
    file), in eval mode, and detaches the adapter from the network a reload replaces. ``tracker`` names the
    binding whose hook spec to use (default: the one adapter.json records), ``spec`` gives the hook points of an
    adapter object instead, ``side`` the side branch (default: rebuilt from adapter.json). ``verify=False``
    fuses a network other than the one the adapter was trained with. ``enabled=False`` loads and checks the
    same network the same way and runs it without the adapter: the baseline of a comparison.
    """
    if isinstance(net, nn.Module):
        raise FusionAdapterError(
            f"fused() takes pytracking's network wrapper, not the network ({type(net).__name__}); attach to a network "
            "with fa.load_fused(adapter_dir, net=net) or fa.attach(net, adapter, side, tracker=...)"
        )
    load = getattr(type(net), "load_network", None)
    if not callable(load) or not hasattr(net, "net_path"):
        raise FusionAdapterError(
            f"fused() takes pytracking's network wrapper (params.net, e.g. NetWithBackbone(net_path=...)), whose "
            f"load_network() loads .net from .net_path; a {type(net).__name__} has no load_network()/net_path. For a "
            "network you already hold, use fa.load_fused(adapter_dir, net=net)"
        )
    fusion = Fusion(adapter, side, tracker, spec, verify, enabled)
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
