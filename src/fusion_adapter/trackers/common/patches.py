"""Search-region sampling shared by the online trackers: a (square or rectangular) patch around a centre.

:func:`place_patch` decides which image region a patch covers. With ``border_mode='replicate'`` it is the
requested region, wherever it lies (pixels outside the image repeat the border). With ``'inside_major'``
(pytracking's mode of that name) the region first shrinks, by at most ``max_scale_change``, until it fits
the image along the image's major axis (the smaller of the two size ratios), and is then moved inside the
image; along an axis where it is still larger than the image it is centred on the image instead.

:func:`sample_patch` resamples that region to ``output_size`` pixels with kornia's ``crop_and_resize``
(bilinear, corners on the first and last output pixel centres, border replication). When one output pixel
covers at least two image pixels the image is first average-pooled by that integer factor, so that large
regions are not aliased. Sizes and centres are in x, y order (width, height), like boxes; coordinates are
continuous (pixel i covers [i, i+1)). Any number of channels is sampled alike (RGB plus depth or thermal).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from kornia.geometry.transform import crop_and_resize

from ...errors import FusionAdapterError

__all__ = ["BORDER_MODES", "Patch", "place_patch", "sample_patch"]

BORDER_MODES = ("replicate", "inside_major")


def _pair(value: float | Sequence[float], name: str) -> tuple[float, float]:
    if isinstance(value, (int, float)):
        return float(value), float(value)
    values = [float(v) for v in value]
    if len(values) != 2:
        raise FusionAdapterError(f"{name} must be a number or a (width, height) pair, got {value!r}")
    return values[0], values[1]


@dataclass(frozen=True)
class Patch:
    """A resampled image region: ``image`` (1, C, oh, ow), its top-left corner ``tl`` (x, y) and ``size`` (w, h)
    in image pixels (float64 / floats)."""

    image: torch.Tensor
    tl: torch.Tensor
    size: tuple[float, float]

    @property
    def output_size(self) -> tuple[int, int]:
        """(width, height) of the patch in pixels."""
        return int(self.image.shape[-1]), int(self.image.shape[-2])

    @property
    def scale(self) -> torch.Tensor:
        """Image pixels per patch pixel (x, y), float64."""
        ow, oh = self.output_size
        return torch.tensor([self.size[0] / ow, self.size[1] / oh], dtype=torch.float64)

    @property
    def center(self) -> torch.Tensor:
        """Centre (x, y) of the covered region in image coordinates, float64."""
        return self.tl + torch.tensor(self.size, dtype=torch.float64) / 2

    @property
    def region(self) -> list[float]:
        """The covered region as x, y, w, h floats (a tracker's ``search_area_box``)."""
        return [float(self.tl[0]), float(self.tl[1]), self.size[0], self.size[1]]

    def box_to_patch(self, box: torch.Tensor) -> torch.Tensor:
        """An image box x, y, w, h (float64) in patch pixel coordinates."""
        box = box.to(torch.float64)
        scale = self.scale
        return torch.cat([(box[:2] - self.tl) / scale, box[2:4] / scale])

    def box_to_image(self, box: torch.Tensor) -> torch.Tensor:
        """A patch box x, y, w, h in image coordinates (float64)."""
        box = box.detach().to(device="cpu", dtype=torch.float64)
        scale = self.scale
        return torch.cat([self.tl + box[:2] * scale, box[2:4] * scale])


def place_patch(
    center: torch.Tensor,
    size: float | Sequence[float],
    image_hw: Sequence[int],
    border_mode: str = "replicate",
    max_scale_change: float | None = None,
) -> tuple[torch.Tensor, tuple[float, float]]:
    """Top-left corner (x, y) float64 and size (w, h) of the region to sample around ``center`` (x, y); see the
    module docstring for the border modes. ``max_scale_change`` None lets 'inside_major' shrink without bound."""
    if border_mode not in BORDER_MODES:
        raise FusionAdapterError(f"border_mode must be one of {BORDER_MODES}, got {border_mode!r}")
    height, width = int(image_hw[0]), int(image_hw[1])
    sw, sh = _pair(size, "size")
    if not (sw > 0 and sh > 0):
        raise FusionAdapterError(f"patch size must be positive, got {(sw, sh)}")
    center = center.to(torch.float64)
    inside = border_mode == "inside_major"
    if inside:
        shrink = max(min(sw / width, sh / height), 1.0)
        if max_scale_change is not None:
            shrink = min(shrink, max_scale_change)
        sw, sh = sw / shrink, sh / shrink
    half = torch.tensor([sw / 2, sh / 2], dtype=torch.float64)
    tl = center - half
    br = center + half
    if inside:
        im_sz = torch.tensor([width, height], dtype=torch.float64)
        shift = (-tl).clamp(min=0) - (br - im_sz).clamp(min=0)
        tl, br = tl + shift, br + shift
        outside = ((-tl).clamp(min=0) + (br - im_sz).clamp(min=0)) / 2
        tl = torch.where(outside > 0, -outside, tl)
    return tl, (sw, sh)


def sample_patch(
    image: torch.Tensor,
    center: torch.Tensor,
    size: float | Sequence[float],
    output_size: int | Sequence[int],
    border_mode: str = "replicate",
    max_scale_change: float | None = None,
) -> Patch:
    """The region of ``size`` (w, h) image pixels around ``center`` (x, y) of ``image`` (1, C, H, W), placed by
    :func:`place_patch` and resampled to ``output_size`` (w, h) pixels."""
    if image.dim() != 4 or image.shape[0] != 1:
        raise FusionAdapterError(f"image must be (1, C, H, W), got {tuple(image.shape)}")
    out_w, out_h = (int(v) for v in _pair(output_size, "output_size"))
    if out_w < 1 or out_h < 1:
        raise FusionAdapterError(f"output_size must be positive, got {output_size!r}")
    tl, (sw, sh) = place_patch(center, size, image.shape[-2:], border_mode, max_scale_change)
    step_x, step_y = sw / out_w, sh / out_h
    step = min(step_x, step_y)
    factor = int(step) if step >= 2 else 1
    source = F.avg_pool2d(image, factor, ceil_mode=True) if factor > 1 else image
    # Centres of the first and last output pixels, in source pixels.
    lo = (tl + torch.tensor([0.5 * step_x, 0.5 * step_y], dtype=torch.float64)) / factor - 0.5
    hi = (tl + torch.tensor([(out_w - 0.5) * step_x, (out_h - 0.5) * step_y], dtype=torch.float64)) / factor - 0.5
    corners = torch.tensor(
        [[[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]], dtype=torch.float32, device=image.device
    )
    patch = crop_and_resize(source, corners, (out_h, out_w), padding_mode="border")
    return Patch(patch, tl, (sw, sh))
