"""Frame and box checks shared by the online trackers (ToMP, DiMP, ATOM).

Trackers take HxWx3 uint8 RGB numpy frames; grayscale frames (HxW or HxWx1) are replicated to three
channels and RGBA frames lose their alpha channel, so every tracker accepts the same inputs and says
the same thing about bad ones. A tracker whose fused network reads a second sensor (``aux_channels``
C > 0) takes stacked frames H x W x (3 + C) instead (RGB, then the sensor's channels) and crops all of
them. Boxes are x, y, w, h in pixels (continuous coordinates: the box covers [x, x+w) x [y, y+h)); a
box must have a positive size and overlap the image.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from ...errors import FusionAdapterError, OptionError

__all__ = ["check_box", "check_frame", "check_frame_size", "frame_to_tensor"]


def frame_to_tensor(image: np.ndarray, device: torch.device | str, aux_channels: int = 0) -> torch.Tensor:
    """A checked frame as a float tensor (1, 3 + aux_channels, H, W) with values 0..255 on ``device``."""
    tensor = torch.from_numpy(np.ascontiguousarray(check_frame(image, aux_channels))).to(device)
    return tensor.permute(2, 0, 1).unsqueeze(0).float()


def check_frame(image: np.ndarray, aux_channels: int = 0) -> np.ndarray:
    """The checked frame as H x W x (3 + aux_channels) uint8 (grayscale replicated, RGBA without alpha)."""
    if not isinstance(image, np.ndarray):
        raise OptionError(f"frames must be numpy arrays (HxWx3 uint8 RGB), got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise OptionError(
            f"frames must be uint8 (0..255 RGB), got dtype {image.dtype}; convert with (x * 255).astype(np.uint8)"
        )
    if aux_channels:
        if image.ndim != 3 or image.shape[2] != 3 + aux_channels:
            raise FusionAdapterError(
                f"this tracker's side branches read {aux_channels} aux channel(s), so frames must be stacked "
                f"HxWx{3 + aux_channels} (RGB, then the second sensor's channels), got shape {image.shape}; load the "
                "sequence with a second-sensor reader (e.g. fa.data.load_depthtrack)"
            )
    else:
        image = _as_rgb(image)
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise FusionAdapterError(f"empty frame of shape {image.shape}")
    return image


def _as_rgb(image: np.ndarray) -> np.ndarray:
    """HxWx3 from an RGB, grayscale (HxW, HxWx1) or RGBA frame."""
    if image.ndim == 2:
        image = image[:, :, None]
    if image.ndim != 3 or image.shape[2] not in (1, 3, 4):
        raise FusionAdapterError(
            f"frames must be HxWx3 RGB (HxW or HxWx1 grayscale and HxWx4 RGBA are converted), got shape {image.shape}"
        )
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    return image[:, :, :3]


def check_frame_size(tensor: torch.Tensor, image_hw: tuple[int, int]) -> None:
    """Refuse a frame (1, 3, H, W) whose size differs from the sequence's first frame ``(H, W)``."""
    if tuple(tensor.shape[-2:]) != tuple(image_hw):
        raise FusionAdapterError(
            f"frame size {tensor.shape[-1]}x{tensor.shape[-2]} differs from the first frame's "
            f"{image_hw[1]}x{image_hw[0]}; re-initialize the tracker for a new sequence"
        )


def check_box(box: Sequence[float], width: int, height: int) -> torch.Tensor:
    """The box x, y, w, h as a float64 tensor, after checking it is four finite numbers with a positive size that
    overlap the ``width`` x ``height`` image."""
    try:
        values = [float(v) for v in box]
    except (TypeError, ValueError) as exc:
        raise FusionAdapterError(f"box must be four numbers x, y, w, h; got {box!r}") from exc
    if len(values) != 4:
        raise FusionAdapterError(f"box must be four numbers x, y, w, h; got {len(values)} values")
    x, y, w, h = values
    if not all(math.isfinite(v) for v in values):
        raise FusionAdapterError(f"box contains NaN or infinity: {values}")
    if w <= 0 or h <= 0:
        raise FusionAdapterError(f"box width and height must be positive, got w={w}, h={h}")
    if x >= width or y >= height or x + w <= 0 or y + h <= 0:
        raise FusionAdapterError(f"box {values} lies outside the {width}x{height} image")
    return torch.tensor(values, dtype=torch.float64)
