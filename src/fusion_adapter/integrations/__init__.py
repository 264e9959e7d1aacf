"""Run fused trackers where the field evaluates them: the got10k toolkit, the VOT toolkit (TraX), pytracking, OSTrack.

    from fusion_adapter.integrations import got10k, pytracking
    ExperimentGOT10k("GOT-10k", subset="val").run(got10k.tracker("runs/x/adapter", checkpoint="ToMP50.pth.tar"))
    params.net = pytracking.fused(params.net, "runs/x/adapter")    # in a pytracking parameter file
    self.network = ostrack.fused(self.network, "runs/y/adapter")   # in an OSTrack tracker class
    # VOT toolkit, trackers.ini:  protocol = trax  /  command = fusion-adapter vot --adapter runs/x/adapter ...

The same adapter directory serves all four. Each submodule imports its toolkit only when it is used,
so this package imports without any of them; a missing toolkit is a :class:`ToolkitMissingError` that
names the extra to install. Adapters loaded for tracking are put in eval mode (dropout off, fused
memory frames reused), and :func:`warn_if_tracked_in_training_mode` warns when a fused model is run
without autograd while its adapter is still in training mode.
"""

from __future__ import annotations

import importlib
import os
import re
import warnings
import weakref
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

from ..errors import FusionAdapterError

if TYPE_CHECKING:
    from ..attach import FusedModel

__all__ = [
    "ToolkitMissingError",
    "adapter_result_name",
    "TrainingModeWarning",
    "fused_for_tracking",
    "online_tracker",
    "require",
    "safe_name",
    "warn_if_tracked_in_training_mode",
]

_SUBMODULES = ("got10k", "vot", "pytracking", "ostrack")
_HOOKED: weakref.WeakSet[Any] = weakref.WeakSet()  # adapters that carry the training-mode check
_WARNED: weakref.WeakSet[Any] = weakref.WeakSet()  # adapters already warned about


class ToolkitMissingError(FusionAdapterError, ImportError):
    """A toolkit an integration drives (got10k, vot-trax, vot-toolkit) is not installed."""


class TrainingModeWarning(UserWarning):
    """A fused model tracks (runs without autograd) while its adapter is in training mode."""


def require(module: str, *, package: str, extra: str) -> ModuleType:
    """Import ``module`` of a toolkit, or raise :class:`ToolkitMissingError` saying what to install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ToolkitMissingError(
            f"{package} is not installed here ({module} does not import: {exc}); install it with "
            f"pip install 'fusion-adapter[{extra}]' (or pip install {package})"
        ) from exc


def fused_for_tracking(
    directory: str | os.PathLike,
    *,
    device: str | None = None,
    verify: bool = True,
    **network_kwargs: Any,
) -> FusedModel:
    """``fa.load_fused(directory, ...)`` in eval mode, moved to ``device``: a fused network ready to track.

    A freshly loaded adapter is in training mode; tracking with it would keep dropout on and re-fuse
    memory frames every frame, so every integration loads through here.
    """
    from ..checkpoint import load_fused

    fused = load_fused(directory, verify=verify, **network_kwargs)
    if device is not None:
        fused.to(device)
    fused.eval()
    warn_if_tracked_in_training_mode(fused)
    return fused


def online_tracker(
    source: Any,
    *,
    params: dict[str, Any] | None = None,
    device: str | None = None,
    **network_kwargs: Any,
) -> tuple[Any, str]:
    """An ``initialize(image, box)`` / ``track(image)`` tracker and a default name, from what a user has.

    ``source`` is an adapter directory (its recorded tracker is rebuilt with ``network_kwargs``, e.g.
    ``checkpoint=`` or ``pretrained=True``, and fused), a ``FusedModel`` (its binding's online tracker),
    or an object that already has ``initialize`` and ``track`` (a plain tracker, used as it is).
    """
    from ..attach import FusedModel

    params = dict(params or {})
    if isinstance(source, (str, os.PathLike)):
        directory = Path(source)
        fused = fused_for_tracking(directory, device=device, **network_kwargs)
        return fused.online_tracker(**params), adapter_result_name(fused.tracker_name, directory)
    if network_kwargs:
        raise FusionAdapterError(
            f"{', '.join(sorted(network_kwargs))} build a network from an adapter directory; this source is "
            f"a {type(source).__name__}, which brings its own network: leave them out"
        )
    if isinstance(source, FusedModel):
        if device is not None:
            source.to(device)
        warn_if_tracked_in_training_mode(source)
        return source.online_tracker(**params), safe_name(f"{source.tracker_name or 'fused'}-fused")
    if callable(getattr(source, "initialize", None)) and callable(getattr(source, "track", None)):
        if params or device is not None:
            raise FusionAdapterError(
                "params= and device= configure a tracker built here from an adapter directory or a FusedModel; "
                f"this {type(source).__name__} is already built: configure it when you create it"
            )
        return source, safe_name(type(source).__name__)
    raise FusionAdapterError(
        f"cannot track with a {type(source).__name__}: pass an adapter directory (from fa.save_adapter or "
        "fusion-adapter train), a FusedModel (fa.attach / fa.load_fused), or a tracker with initialize(image, box) "
        "and track(image)"
    )


def adapter_result_name(tracker: str | None, directory: str | os.PathLike) -> str:
    """The default name of a saved adapter's results: tracker, run folder and a prefix of the adapter's identity.

    Every trained run writes ``<run>/adapter``, so the folder name alone would give every run the same name, and
    a toolkit that skips sequences whose results exist would report another run's numbers as this one's.
    """
    from ..checkpoint import read_adapter_info

    directory = Path(directory).resolve()
    run = directory.parent.name if directory.name == "adapter" else directory.name
    identity = read_adapter_info(directory).adapter_sha256 or ""
    return safe_name(f"{tracker or 'fused'}-{run}-{identity[:8]}")


def safe_name(name: str) -> str:
    """``name`` with the characters a toolkit's result folder cannot hold replaced by '_'."""
    cleaned = re.sub(r"[^A-Za-z0-9_.+-]+", "_", name).strip("._")
    return cleaned or "tracker"


def warn_if_tracked_in_training_mode(fused: FusedModel) -> None:
    """Warn (once per adapter) when the adapter runs without autograd in training mode: tracking with dropout on.

    Training runs with autograd on, so the warning fires only for what looks like tracking; a second
    call on the same adapter adds no second hook.
    """
    adapter = fused.adapter
    if adapter in _HOOKED:
        return

    def check(module: Any, args: Any) -> None:
        import torch

        if torch.jit.is_tracing() or torch.compiler.is_compiling():
            return  # an export or compile traces the adapter: no Python-side checks in the graph
        if module.training and not torch.is_grad_enabled() and module not in _WARNED:
            _WARNED.add(module)
            warnings.warn(
                "the fusion adapter runs without autograd (tracking) but is in training mode: dropout stays on "
                "and memory frames are fused again every frame with features that change each time; call "
                "fused.eval() before tracking (fusion_adapter.integrations.fused_for_tracking does)",
                TrainingModeWarning,
                stacklevel=2,
            )

    adapter.register_forward_pre_hook(check)
    _HOOKED.add(adapter)


def __getattr__(name: str) -> Any:
    """``fusion_adapter.integrations.got10k`` / ``.vot`` / ``.pytracking`` / ``.ostrack`` import on first use."""
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
