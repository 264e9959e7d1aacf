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
    namespace = {"__module__": module or "__main__", "__qualname__": qualname}
    cls = type(qualname.rpartition(".")[2] or "Foreign", (InertObject,), namespace)
    return cls, full_name


_REFUSED_GLOBAL = re.compile(r"GLOBAL (\S+)")
_UNPICKLER_DETAIL = re.compile(r"WeightsUnpickler error: ([^\n]*)")
_WEIGHTS_ONLY_REFUSAL = "Weights only load failed"


def _file_kind(path: str) -> str:
    """'zip' (torch.save's format), 'pickle' (the legacy format, a pickle stream) or 'other'."""
    with open(path, "rb") as f:
        head = f.read(4)
    if head == b"PK\x03\x04":
        return "zip"
    return "pickle" if head[:1] == b"\x80" else "other"


def _not_a_checkpoint(path: str, detail: str) -> CheckpointError:
    return CheckpointError(
        f"{path} is not a torch checkpoint ({detail}); pass the tracker's weights: a pytracking .pth.tar "
        "(torch.save) or a .safetensors file"
    )


def _holds_code(path: str, exc: BaseException) -> CheckpointError:
    """The error for a pickle that needs more than inert stand-ins: torch's own advice to load it with
    ``weights_only=False`` (which runs the file's code) is deliberately not passed on."""
    text = str(exc)
    named = _REFUSED_GLOBAL.search(text)
    detail = f"it calls or builds {named.group(1)}" if named else None
    if detail is None:
        found = _UNPICKLER_DETAIL.search(text)
        detail = found.group(1).strip() if found else "pickled objects that are not plain data"
    return CheckpointError(
        f"{path} holds code, not only data ({detail}): fusion-adapter never runs code from a checkpoint and will "
        "not load it. Get the weights as a .safetensors file or as a plain state dict saved with "
        "torch.save(net.state_dict()) from a source you trust"
    )


def load_pytracking_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> Any:
    """The whole unpickled checkpoint (weights-only), foreign objects replaced by ``InertObject`` stand-ins."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MissingFileError(f"checkpoint {path!r} does not exist")
    kind = _file_kind(path)
    if kind == "other":
        raise _not_a_checkpoint(path, "neither a torch.save zip archive nor a pickle: perhaps a text or HTML file")
    names: list[str] = []
    if kind == "zip":
        try:
            names = sorted(torch.serialization.get_unsafe_globals_in_checkpoint(path))
        except Exception as exc:
            raise CheckpointError(
                f"{path} is not a readable torch.save checkpoint ({exc}); it is truncated or damaged: copy it again"
            ) from None
    for _ in range(64):  # legacy (non-zip) files name their foreign globals one load attempt at a time
        with torch.serialization.safe_globals([_stand_in(n) for n in names]):
            try:
                return torch.load(path, map_location=map_location, weights_only=True)
            except Exception as exc:
                text = str(exc)
                match = _UNSAFE_GLOBAL.search(text)
                if match is not None and match.group(1) not in names:
                    names.append(match.group(1))
                    continue
                if _WEIGHTS_ONLY_REFUSAL in text:
                    raise _holds_code(path, exc) from None
                raise CheckpointError(
                    f"{path} is not a readable torch checkpoint ({type(exc).__name__}: {text or 'no details'}); "
                    "it is truncated or damaged: copy it again"
                ) from None
    raise CheckpointError(f"{path}: too many foreign classes pickled in the checkpoint ({len(names)})")


def load_pytracking_state_dict(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> dict[str, torch.Tensor]:
    """The network weights of a pytracking checkpoint (its ``'net'`` entry; a bare state dict also works)."""
    checkpoint = load_pytracking_checkpoint(path, map_location)
    if isinstance(checkpoint, Mapping) and "net" in checkpoint:
        weights = checkpoint["net"]
    elif (
        isinstance(checkpoint, Mapping) and checkpoint and all(isinstance(v, torch.Tensor) for v in checkpoint.values())
    ):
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
