"""Batch layouts of pytracking's training passes: frames x sequences, flattened frame-major.

pytracking's networks take the frames of several sequences either as (frames, sequences, C, H, W) or
flattened to (frames * sequences, C, H, W) with row ``f * sequences + s``; these helpers turn the first
into the second and check what a training forward receives.
"""

from __future__ import annotations

import torch

from ..errors import FusionAdapterError


def flatten_frames(x: torch.Tensor) -> torch.Tensor:
    """(frames, sequences, C, H, W) -> (frames * sequences, C, H, W), frame-major; 4-D tensors pass as they are."""
    return x.reshape(-1, *x.shape[-3:]) if x.dim() == 5 else x


def frame_major_images(images: torch.Tensor, count: int, who: str) -> torch.Tensor:
    """``images`` flattened frame-major, checked to hold ``count`` images (frames * sequences, as the boxes say)."""
    images = flatten_frames(images)
    if images.dim() != 4 or images.shape[0] != count:
        raise FusionAdapterError(
            f"{who}: images must be (frames, sequences, 3, H, W) or flattened frame-major to ({count}, 3, H, W) as "
            f"their boxes say, got {tuple(images.shape)}"
        )
    return images
