"""Training checkpoints: one format (safetensors tensors plus JSON metadata, written atomically, never pickled).

Every trainer's run folder holds ``checkpoints/epoch-NNNN.safetensors`` after each epoch and
``checkpoints/interrupted.safetensors`` after Ctrl-C; a resume tries the interruption's first, then the
end-of-epoch ones, newest first (:func:`checkpoint_candidates`). An optimizer's state is stored as named
tensors plus its JSON-ready parameter groups.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save as save_safetensors_bytes

from ..errors import FusionAdapterError
from ..fileio import atomic_write_bytes

__all__ = [
    "CHECKPOINT_FORMAT",
    "INTERRUPTED",
    "ResumeWarning",
    "UnreadableCheckpointError",
    "checkpoint_candidates",
    "checkpoint_path",
    "list_checkpoints",
    "read_run_checkpoint",
    "write_run_checkpoint",
]

CHECKPOINT_FORMAT = "fusion-adapter-train/2"
INTERRUPTED = "interrupted.safetensors"
_EPOCH_FILE = re.compile(r"^epoch-(\d+)\.safetensors$")


class UnreadableCheckpointError(FusionAdapterError):
    """A training checkpoint that cannot be read (truncated, damaged); a resume falls back to an older one."""


class ResumeWarning(UserWarning):
    """A resume skipped an unreadable checkpoint and continued from an older one."""


def checkpoint_path(directory: Path, epoch: int) -> Path:
    """Where the checkpoint taken after ``epoch`` completed epochs lives."""
    return directory / f"epoch-{epoch:04d}.safetensors"


def list_checkpoints(directory: Path) -> list[tuple[int, Path]]:
    """(epoch, path) of every end-of-epoch checkpoint in ``directory``, oldest first."""
    if not directory.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in directory.iterdir() if (m := _EPOCH_FILE.match(p.name))]
    return sorted(found)


def write_run_checkpoint(
    path: Path,
    tensors: Mapping[str, torch.Tensor],
    metadata: Mapping[str, Any],
) -> None:
    """Write tensors and JSON-ready metadata to one safetensors file, atomically."""
    payload = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    text = {"format": CHECKPOINT_FORMAT, **{k: json.dumps(v) for k, v in metadata.items()}}
    atomic_write_bytes(path, save_safetensors_bytes(payload, metadata=text))


def read_run_checkpoint(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a :func:`write_run_checkpoint` file: (tensors, metadata); an unreadable file names the fix."""
    try:
        with safe_open(str(path), framework="pt") as handle:
            raw = handle.metadata() or {}
            tensors = {k: handle.get_tensor(k) for k in handle.keys()}  # noqa: SIM118 (safe_open has no iterator)
        if raw.get("format") == CHECKPOINT_FORMAT:
            metadata = {k: json.loads(v) for k, v in raw.items() if k != "format"}
    except Exception as exc:  # every unreadable file gets the same actionable message
        raise UnreadableCheckpointError(
            f"{path} is not a readable training checkpoint ({exc}); delete it to resume from an earlier one"
        ) from None
    if raw.get("format") != CHECKPOINT_FORMAT:
        raise FusionAdapterError(
            f"{path} is not a fusion-adapter training checkpoint (format {raw.get('format')!r}); "
            "start a new run in another folder"
        )
    return tensors, metadata


def checkpoint_candidates(directory: Path) -> list[Path]:
    """The checkpoints a resume may continue, in the order it tries them: an interruption's, then the
    end-of-epoch ones, newest first."""
    interrupted = directory / INTERRUPTED
    epochs = [path for _, path in reversed(list_checkpoints(directory))]
    return ([interrupted] if interrupted.is_file() else []) + epochs


def prefixed(tensors: Mapping[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """The tensors whose names start with ``prefix``, the prefix taken off."""
    return {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}


def optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
    """An optimizer's state as named tensors (``<param index>.<name>``) and its JSON-ready parameter groups."""
    state = optimizer.state_dict()
    tensors = {}
    for index, entries in state["state"].items():
        for name, value in entries.items():
            if not isinstance(value, torch.Tensor):
                value = torch.tensor(value)
            tensors[f"{index}.{name}"] = value
    return tensors, state["param_groups"]


def load_optimizer(optimizer: torch.optim.Optimizer, tensors: Mapping[str, torch.Tensor], groups: list) -> None:
    """Put the state :func:`optimizer_tensors` took back into ``optimizer``."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        index, name = key.split(".", 1)
        state.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": groups})


