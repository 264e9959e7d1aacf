"""Training state on disk: epoch checkpoints, random-generator states and frozen-tensor checksums.

A checkpoint is one ``torch.save`` file of tensors and plain Python data (no classes), written
atomically and read back with ``torch.load(weights_only=True)``, so loading one never runs code.
"""

from __future__ import annotations

import hashlib
import io
import random
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import FusionAdapterError
from ..fileio import atomic_write_bytes

CHECKPOINT_FORMAT = "fusion-adapter-train"
CHECKPOINT_VERSION = 1
_CHECKPOINT_NAME = re.compile(r"^epoch-(\d+)\.pt$")


def capture_rng() -> torch.Tensor:
    """This process's generator states (torch CPU and CUDA, Python ``random``, NumPy's global) as bytes."""
    version, mt_state, gauss = random.getstate()
    python = torch.tensor(list(mt_state), dtype=torch.int64)
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    floats = torch.tensor(
        [
            float(version),
            -1.0 if gauss is None else 1.0,
            0.0 if gauss is None else gauss,
            np_pos,
            np_has_gauss,
            np_gauss,
        ],
        dtype=torch.float64,
    )
    parts = [
        torch.get_rng_state(),
        python.view(torch.uint8),
        torch.from_numpy(np.asarray(np_keys, dtype=np.int64)).view(torch.uint8),
        floats.view(torch.uint8),
    ]
    if torch.cuda.is_available():
        parts.append(torch.cuda.get_rng_state())
    return torch.cat([p.reshape(-1) for p in parts])


def restore_rng(payload: torch.Tensor) -> None:
    """Set the generators from :func:`capture_rng`'s bytes (taken by a process on the same kind of device)."""
    sizes = [
        torch.get_rng_state().numel(),
        625 * 8,
        624 * 8,
        6 * 8,
    ]
    expected = sum(sizes) + (torch.cuda.get_rng_state().numel() if torch.cuda.is_available() else 0)
    if payload.numel() != expected:
        raise FusionAdapterError(
            "the checkpoint's random-generator states come from another kind of machine (CPU-only vs CUDA); "
            "resume on the same kind of device it was started on"
        )
    offset = 0
    chunks = []
    for size in sizes:
        chunks.append(payload[offset : offset + size].clone())
        offset += size
    torch.set_rng_state(chunks[0])
    floats = chunks[3].view(torch.float64).tolist()
    mt_state = tuple(int(v) for v in chunks[1].view(torch.int64).tolist())
    random.setstate((int(floats[0]), mt_state, None if floats[1] < 0 else floats[2]))
    np.random.set_state(
        ("MT19937", chunks[2].view(torch.int64).numpy().astype(np.uint32), int(floats[3]), int(floats[4]), floats[5])
    )
    if torch.cuda.is_available():
        torch.cuda.set_rng_state(payload[offset:].clone())


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` (tensors and plain data) to ``path`` atomically."""
    buffer = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **state}, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (weights-only unpickling: no code runs)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unreadable file gets the same actionable message
        raise FusionAdapterError(
            f"{path} is not a readable training checkpoint ({exc}); delete it to resume from an earlier one"
        ) from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise FusionAdapterError(f"{path} is not a fusion-adapter training checkpoint")
    if int(state.get("version", 0)) > CHECKPOINT_VERSION:
        raise FusionAdapterError(
            f"{path} was written by a newer fusion-adapter (format {state['version']}); upgrade to resume it"
        )
    return state


def checkpoint_path(directory: Path, epoch: int) -> Path:
    """Where the checkpoint taken after ``epoch`` completed epochs lives."""
    return directory / f"epoch-{epoch:04d}.pt"


def list_checkpoints(directory: Path) -> list[tuple[int, Path]]:
    """(epoch, path) of every checkpoint in ``directory``, oldest first."""
    if not directory.is_dir():
        return []
    found = []
    for path in directory.iterdir():
        match = _CHECKPOINT_NAME.match(path.name)
        if match:
            found.append((int(match.group(1)), path))
    return sorted(found)


def prune_checkpoints(directory: Path, keep: int) -> None:
    """Delete all but the newest ``keep`` checkpoints."""
    for _, path in list_checkpoints(directory)[:-keep]:
        path.unlink(missing_ok=True)


def tensor_digest(tensor: torch.Tensor) -> str:
    """SHA-256 of a tensor's dtype, shape and bytes."""
    data = tensor.detach().contiguous().cpu()
    h = hashlib.sha256(f"{data.dtype}{tuple(data.shape)}".encode())
    h.update(data.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def frozen_checksums(modules: dict[str, nn.Module], exclude: Iterable[str] = ()) -> dict[str, str]:
    """Digest of every parameter and buffer of ``modules`` (``prefix.name``), except names under ``exclude``."""
    skipped = tuple(exclude)
    digests = {}
    for prefix, module in modules.items():
        for name, tensor in [
            *module.named_parameters(remove_duplicate=False),
            *module.named_buffers(remove_duplicate=False),
        ]:
            full = f"{prefix}.{name}"
            if any(full == s or full.startswith(s + ".") for s in skipped):
                continue
            digests[full] = tensor_digest(tensor)
    return digests


def combined_digest(digests: dict[str, str]) -> str:
    """One SHA-256 over a name -> digest mapping (order independent)."""
    h = hashlib.sha256()
    for name in sorted(digests):
        h.update(f"{name}={digests[name]};".encode())
    return h.hexdigest()
