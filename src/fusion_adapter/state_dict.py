"""Module weights in and out: one strict loader, one loader of a subset of parameters, shared tensors once.

Every weight file the library reads goes through :func:`load_state_dict_strict`, which lists every
missing, unexpected and mis-shaped key in one error, and restores keys of tensors a module shares
(safetensors stores a shared tensor once, under one name: :func:`unique_state_dict`). Fine-tuned
tracker parts (an end-to-end step's output) load with :func:`load_parameters`. :func:`frozen_part_checksums`
digests the frozen parts of a fused tracker, which training records (``frozen_sha256``) and ``load_fused``
checks.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import nn

from .errors import FusionAdapterError, MissingFileError

_MAX_LISTED = 25


class CheckpointError(FusionAdapterError, RuntimeError):
    """A weight file cannot be read, or its weights do not fit the network."""


def _storage_key(tensor: torch.Tensor) -> tuple[int, int, tuple[int, ...], tuple[int, ...]]:
    return (tensor.untyped_storage().data_ptr(), tensor.storage_offset(), tuple(tensor.shape), tuple(tensor.stride()))


def unique_state_dict(module: nn.Module) -> dict[str, torch.Tensor]:
    """The state dict as contiguous CPU copies, each shared tensor once (under its first name)."""
    seen: set[tuple] = set()
    state = {}
    for key, tensor in module.state_dict().items():
        view = _storage_key(tensor)
        if tensor.numel() and view in seen:
            continue
        seen.add(view)
        state[key] = tensor.detach().contiguous().cpu().clone()
    return state


def _with_shared_keys(module: nn.Module, state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``state_dict`` plus the keys of tensors ``module`` shares with a key that is present."""
    completed = dict(state_dict)
    groups: dict[tuple, list[str]] = {}
    for key, tensor in module.state_dict().items():
        if tensor.numel():
            groups.setdefault(_storage_key(tensor), []).append(key)
    for names in groups.values():
        present = [n for n in names if n in completed]
        if present:
            for name in names:
                completed.setdefault(name, completed[present[0]])
    return completed


def _listing(title: str, items: list[str]) -> str:
    shown = "\n    ".join(items[:_MAX_LISTED])
    more = f"\n    ... and {len(items) - _MAX_LISTED} more" if len(items) > _MAX_LISTED else ""
    return f"  {title} ({len(items)}):\n    {shown}{more}"


def load_state_dict_strict(
    module: nn.Module,
    state_dict: Mapping[str, torch.Tensor],
    source: str = "state dict",
    hint: str = "Build the network with the configuration the weights were trained with.",
) -> None:
    """``module.load_state_dict(strict=True)`` with one error listing every missing, unexpected and
    mis-shaped key (``hint`` ends it: how to fix it for this kind of network)."""
    state_dict = _with_shared_keys(module, state_dict)
    own = module.state_dict()
    missing = sorted(k for k in own if k not in state_dict)
    unexpected = sorted(k for k in state_dict if k not in own)
    not_tensors = sorted(k for k in own if k in state_dict and not isinstance(state_dict[k], torch.Tensor))
    mismatched = sorted(
        f"{k}: checkpoint {tuple(state_dict[k].shape)}, network {tuple(own[k].shape)}"
        for k in own
        if k in state_dict and isinstance(state_dict[k], torch.Tensor) and state_dict[k].shape != own[k].shape
    )
    if missing or unexpected or mismatched or not_tensors:
        parts = [f"{source} does not match {type(module).__name__}:"]
        for title, items in (
            ("missing keys", missing),
            ("unexpected keys", unexpected),
            ("shape mismatches", mismatched),
            ("entries that are not tensors", not_tensors),
        ):
            if items:
                parts.append(_listing(title, items))
        parts.append(f"  {hint}")
        raise CheckpointError("\n".join(parts))
    module.load_state_dict(state_dict, strict=True)


def read_safetensors(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """Every tensor of a safetensors file; a missing or unreadable file is an error naming it."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"weights file {path} does not exist")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path} is not a readable safetensors file ({exc}); copy it again") from None


def load_matching(module: nn.Module, state: Mapping[str, torch.Tensor], source: str) -> list[str]:
    """Copy the tensors of ``state`` whose names and shapes ``module`` has (e.g. a backbone out of another
    tracker's weights); returns the names copied, and refuses a file that shares none."""
    own = module.state_dict()
    matching = {k: v for k, v in state.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    if not matching:
        raise CheckpointError(f"{source} shares no tensor name and shape with {type(module).__name__}")
    module.load_state_dict({**own, **matching}, strict=True)
    return sorted(matching)


def load_parameters(module: nn.Module, state: Mapping[str, torch.Tensor], source: str) -> list[str]:
    """Copy ``state`` (a subset of ``module``'s named parameters, e.g. fine-tuned parts) into ``module``.

    Returns the names loaded; names ``module`` does not have and mis-shaped values are an error.
    """
    own = dict(module.named_parameters())
    unknown = sorted(set(state) - set(own))
    if unknown:
        raise CheckpointError(f"{source} holds parameters this network does not have: {unknown[:5]}")
    mismatched = [
        f"{n}: {tuple(v.shape)} vs {tuple(own[n].shape)}" for n, v in state.items() if v.shape != own[n].shape
    ]
    if mismatched:
        raise CheckpointError(f"{source} does not fit this network: {mismatched[:5]}")
    with torch.no_grad():
        for name, value in state.items():
            own[name].copy_(value)
    return sorted(state)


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


def network_digest(net: nn.Module) -> str:
    """One digest of a network's parameters and buffers: the identity of a frozen tracker's weights in results
    records (``network_sha256``), so that results of two releases of a network's weights never mix."""
    return combined_digest(frozen_checksums({"net": net}))


def frozen_part_checksums(
    net: nn.Module, side: nn.Module | Sequence[nn.Module], finetuned: Iterable[str] = ()
) -> dict[str, str]:
    """Digests of a fused tracker's frozen parts: the network (``net.*``, its ``finetuned`` modules left out)
    and the side branches (``side.0.*``, ...), as training records them in adapter.json's ``frozen_sha256``."""
    branches = nn.ModuleList([side] if isinstance(side, nn.Module) and not isinstance(side, nn.ModuleList) else side)
    return frozen_checksums({"net": net, "side": branches}, [f"net.{path}" for path in finetuned])
