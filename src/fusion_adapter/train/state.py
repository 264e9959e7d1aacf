"""Training state that is not weights: random-generator states (exact resume).

The training loop (``loop.py``) stores these in its safetensors checkpoints.
"""

from __future__ import annotations

import random

import numpy as np
import torch

from ..errors import FusionAdapterError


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
