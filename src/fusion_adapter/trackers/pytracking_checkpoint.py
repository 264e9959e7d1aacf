"""Load pytracking ``.pth.tar`` checkpoints without pytracking and without running foreign code.

pytracking checkpoints are ``torch.save`` dicts with the weights under ``'net'``; they also pickle
pytracking objects (``'constructor'`` is an ``ltr.admin.model_constructor.NetConstructor``; trainer
checkpoints add settings and statistics objects), which a plain ``torch.load(weights_only=True)``
refuses. Here every such class or function is replaced by an inert stand-in registered under its
pickled name (found with ``torch.serialization.get_unsafe_globals_in_checkpoint``), so the
weights-only unpickler builds harmless placeholder objects; nothing from the file is imported or run.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from ..errors import MissingFileError
from ..state_dict import CheckpointError, load_state_dict_strict, read_safetensors

__all__ = [
    "CheckpointError",
    "InertObject",
    "load_pytracking_checkpoint",
    "load_pytracking_state_dict",
    "load_state_dict_strict",
    "load_tracker_checkpoint",
]

_UNSAFE_GLOBAL = re.compile(r"GLOBAL (\S+) was not an allowed global")


class InertObject:
    """Placeholder for a pickled foreign object: it records constructor arguments and state, nothing else."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args = args
        self.kwargs = kwargs

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def __repr__(self) -> str:
        return f"<inert stand-in for {type(self).__module__}.{type(self).__qualname__}>"


def _stand_in(full_name: str) -> tuple[type, str]:
    """A fresh InertObject subclass that claims ``full_name`` (module + qualname), for safe_globals."""
    module, _, qualname = full_name.rpartition(".")
    cls = type(qualname.rpartition(".")[2] or "Foreign", (InertObject,), {"__module__": module or "__main__", "__qualname__": qualname})
    return cls, full_name


def _is_zip_checkpoint(path: str) -> bool:
    with open(path, "rb") as f:
        return f.read(4) == b"PK\x03\x04"


def load_pytracking_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> Any:
    """The whole unpickled checkpoint (weights-only), foreign objects replaced by ``InertObject`` stand-ins."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MissingFileError(f"checkpoint {path!r} does not exist")
    names: list[str] = []
    if _is_zip_checkpoint(path):
        try:
            names = sorted(torch.serialization.get_unsafe_globals_in_checkpoint(path))
        except Exception as exc:
            raise CheckpointError(f"{path}: not a readable torch.save checkpoint ({exc})") from exc
    for _ in range(64):  # legacy (non-zip) files name their foreign globals one load attempt at a time
        with torch.serialization.safe_globals([_stand_in(n) for n in names]):
            try:
                return torch.load(path, map_location=map_location, weights_only=True)
            except Exception as exc:
                match = _UNSAFE_GLOBAL.search(str(exc))
                if match is None or match.group(1) in names:
                    raise CheckpointError(f"{path}: cannot be loaded as a weights-only checkpoint: {exc}") from exc
                names.append(match.group(1))
    raise CheckpointError(f"{path}: too many foreign classes pickled in the checkpoint ({len(names)})")


def load_pytracking_state_dict(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """The network weights of a pytracking checkpoint (its ``'net'`` entry; a bare state dict also works)."""
    checkpoint = load_pytracking_checkpoint(path, map_location)
    if isinstance(checkpoint, Mapping) and "net" in checkpoint:
        weights = checkpoint["net"]
    elif isinstance(checkpoint, Mapping) and checkpoint and all(isinstance(v, torch.Tensor) for v in checkpoint.values()):
        weights = checkpoint
    else:
        keys = sorted(checkpoint)[:10] if isinstance(checkpoint, Mapping) else type(checkpoint).__name__
        raise CheckpointError(f"{os.fspath(path)}: no 'net' entry with the network weights (found {keys})")
    if not isinstance(weights, Mapping):
        raise CheckpointError(f"{os.fspath(path)}: 'net' holds a {type(weights).__name__}, expected a state dict")
    return dict(weights)


def load_tracker_checkpoint(
    net: nn.Module, checkpoint: str | os.PathLike[str], family: str, hint: str | None = None
) -> nn.Module:
    """Load a tracker network's weights strictly from a ``.safetensors`` state dict or a pytracking
    ``.pth.tar`` (weights under 'net'); errors name ``family`` and end with ``hint``. Returns ``net`` in eval mode."""
    path = os.fspath(checkpoint)
    state_dict = read_safetensors(path) if path.endswith(".safetensors") else load_pytracking_state_dict(path)
    load_state_dict_strict(
        net,
        state_dict,
        source=f"{family} checkpoint {path}",
        hint=hint or f"Is it a {family} checkpoint? Build the network with the configuration it was trained with.",
    )
    return net.eval()
