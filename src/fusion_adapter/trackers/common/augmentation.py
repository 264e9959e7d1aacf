"""Augmented first-frame samples for the online classifiers of DiMP and ATOM.

At initialisation the tracker cuts one patch around the target that is ``expansion_factor`` times the sample
size (see :func:`expanded_patch_size`) and :func:`augment_initial_patch` turns it into a batch of samples of the
sample size: the identity (the centre crop, always first), integer translations, a horizontal flip, Gaussian blurs
and rotations, in that order (pytracking's order). Every image transform acts on the whole expanded patch, so
blurs and rotations see real image content at the sample border, and is then cropped back to the sample size
around the patch centre moved by the sample's shift. Windows reaching past the patch replicate its border.

Shifts are integer pixels ``(dy, dx)``; a positive shift moves the content down/right in the sample, so the target
centre sits at ``sample centre + shift`` (the training label of a sample is centred there). A relative shift
``(ry, rx)`` means ``(trunc(ry * h / 2), trunc(rx * w / 2))`` pixels, i.e. it is relative to half the sample size,
as pytracking's ``relativeshift`` is. The optional random shift (``random_shift_factor``: uniform in
``+-factor / 2`` of the sample size per axis, truncated to pixels) is drawn, one per sample, for the flip, blur
and rotation samples only: the identity must stay the unaugmented sample and translations keep their exact
offsets. Rotations are about the patch centre, counter-clockwise as displayed for positive angles (OpenCV's and
pytracking's sense), bilinear with border replication. A blur ``(sigma_y, sigma_x)`` uses a Gaussian truncated at
``2 sigma`` per axis with replicated borders.

Everything is tensors in, tensors out, batched where the transforms allow it, on the patch's device and for any
number of channels: each channel is transformed identically and independently, so RGB plus depth or thermal
channels can be augmented in one call. The feature-level dropout samples (:func:`feature_dropout`) are appended by
the trackers after the backbone. All randomness comes from an explicit ``torch.Generator``; passing none uses a
fresh generator seeded with 0, so results never depend on the global random state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from kornia.filters import gaussian_blur2d
from kornia.geometry.transform import hflip, rotate
from torch import Tensor

from ...errors import FusionAdapterError

__all__ = [
    "ATOM_AUGMENTATION",
    "DIMP_AUGMENTATION",
    "AugmentationParams",
    "SampleTransform",
    "augment_initial_patch",
    "expanded_patch_size",
    "feature_dropout",
]

_DEFAULT_SEED = 0


@dataclass(frozen=True)
class AugmentationParams:
    """Which augmented samples to make from the first frame; lists are stored as tuples so instances are constants.

    ``dropout`` is ``(num, prob)`` for :func:`feature_dropout`, or None; ``expansion_factor`` sizes the patch the
    tracker cuts (:func:`expanded_patch_size`); ``random_shift_factor`` 0 disables random shifts.
    """

    fliplr: bool = False
    rotate: tuple[float, ...] = ()
    blur: tuple[tuple[float, float], ...] = ()
    relative_shift: tuple[tuple[float, float], ...] = ()
    dropout: tuple[int, float] | None = None
    expansion_factor: float = 1.0
    random_shift_factor: float = 0.0

    def __post_init__(self) -> None:
        rot = tuple(float(a) for a in self.rotate)
        blur = tuple((float(s[0]), float(s[1])) for s in (_pair(b) for b in self.blur))
        shifts = tuple((float(s[0]), float(s[1])) for s in self.relative_shift)
        if any(s <= 0 for b in blur for s in b):
            raise FusionAdapterError(f"blur sigmas must be positive, got {blur}")
        dropout = None
        if self.dropout is not None:
            num, prob = self.dropout
            if int(num) != num or num < 0 or not 0.0 <= prob <= 1.0:
                raise FusionAdapterError(f"dropout must be (num >= 0, 0 <= prob <= 1), got {self.dropout}")
            dropout = (int(num), float(prob))
        if self.expansion_factor < 1.0:
            raise FusionAdapterError(f"expansion_factor must be >= 1, got {self.expansion_factor}")
        if self.random_shift_factor < 0:
            raise FusionAdapterError(f"random_shift_factor must be >= 0, got {self.random_shift_factor}")
        object.__setattr__(self, "fliplr", bool(self.fliplr))
        object.__setattr__(self, "rotate", rot)
        object.__setattr__(self, "blur", blur)
        object.__setattr__(self, "relative_shift", shifts)
        object.__setattr__(self, "dropout", dropout)
        object.__setattr__(self, "expansion_factor", float(self.expansion_factor))
        object.__setattr__(self, "random_shift_factor", float(self.random_shift_factor))

    @property
    def num_image_samples(self) -> int:
        """Samples :func:`augment_initial_patch` returns: identity + shifts + flip + blurs + rotations."""
        return 1 + len(self.relative_shift) + int(self.fliplr) + len(self.blur) + len(self.rotate)

    @property
    def num_samples(self) -> int:
        """All initial training samples, the feature-dropout copies included."""
        return self.num_image_samples + (self.dropout[0] if self.dropout is not None else 0)

    @classmethod
    def dimp(cls) -> AugmentationParams:
        """pytracking's DiMP parameter-file augmentation."""
        return DIMP_AUGMENTATION

    @classmethod
    def atom(cls) -> AugmentationParams:
        """pytracking's ATOM parameter-file augmentation."""
        return ATOM_AUGMENTATION


def _pair(value: float | Sequence[float]) -> tuple[float, float]:
    if isinstance(value, (int, float)):
        return float(value), float(value)
    if len(value) != 2:
        raise FusionAdapterError(f"expected a number or a pair, got {value!r}")
    return float(value[0]), float(value[1])


_DIAGONAL_SHIFTS = ((0.6, 0.6), (-0.6, 0.6), (0.6, -0.6), (-0.6, -0.6))

DIMP_AUGMENTATION = AugmentationParams(
    fliplr=True,
    rotate=(10, -10, 45, -45),
    blur=((3, 1), (1, 3), (2, 2)),
    relative_shift=_DIAGONAL_SHIFTS,
    dropout=(2, 0.2),
    expansion_factor=2.0,
    random_shift_factor=1 / 3,
)

ATOM_AUGMENTATION = AugmentationParams(
    fliplr=True,
    rotate=(5, -5, 10, -10, 20, -20, 30, -30, 45, -45, -60, 60),
    blur=((2, 0.2), (0.2, 2), (3, 1), (1, 3), (2, 2)),
    relative_shift=_DIAGONAL_SHIFTS,
    dropout=(7, 0.2),
    expansion_factor=2.0,
    random_shift_factor=1 / 3,
)


@dataclass(frozen=True)
class SampleTransform:
    """How one augmented sample was made. ``shift`` is the total integer offset ``(dy, dx)`` of the content in the
    sample (relative, random and global shift together); the target centre is at the sample centre plus it."""

    kind: str  # "identity" | "shift" | "fliplr" | "blur" | "rotate"
    shift: tuple[int, int] = (0, 0)
    relative_shift: tuple[float, float] | None = None
    angle: float | None = None
    sigma: tuple[float, float] | None = None
    random_shift: tuple[int, int] = (0, 0)


def expanded_patch_size(sample_size: Sequence[int], expansion_factor: float) -> tuple[int, int]:
    """Size ``(H, W)`` of the patch to cut for augmentation: ``expansion_factor`` times the sample size, truncated,
    grown by a pixel where needed so that ``H - h`` and ``W - w`` are even and the centre crop is symmetric."""
    h, w = (int(s) for s in sample_size)
    out = []
    for s in (h, w):
        e = max(int(s * expansion_factor), s)
        out.append(e + (e - s) % 2)
    return out[0], out[1]


def _generator_or_default(generator: torch.Generator | None) -> torch.Generator:
    if generator is not None:
        return generator
    return torch.Generator().manual_seed(_DEFAULT_SEED)


def _random_shift(sample_size: tuple[int, int], factor: float, generator: torch.Generator) -> tuple[int, int]:
    if factor <= 0:
        return 0, 0
    u = torch.rand(2, generator=generator, device=generator.device, dtype=torch.float64).tolist()
    return math.trunc((u[0] - 0.5) * sample_size[0] * factor), math.trunc((u[1] - 0.5) * sample_size[1] * factor)


def _crop(image: Tensor, size: tuple[int, int], shift: tuple[int, int]) -> Tensor:
    """Window of ``size`` from ``image (B, C, H, W)`` around its centre, content moved by ``shift``."""
    big_h, big_w = image.shape[-2:]
    h, w = size
    top = (big_h - h + 1) // 2 - shift[0]
    left = (big_w - w + 1) // 2 - shift[1]
    pad = (max(0, -left), max(0, left + w - big_w), max(0, -top), max(0, top + h - big_h))
    if any(pad):
        image = F.pad(image, pad, mode="replicate")
        top, left = top + pad[2], left + pad[0]
    return image[..., top:top + h, left:left + w]


def augment_initial_patch(patch: Tensor, sample_size: Sequence[int], params: AugmentationParams,
                          generator: torch.Generator | None = None,
                          global_shift: Sequence[int] = (0, 0)) -> tuple[Tensor, list[SampleTransform]]:
    """Augmented samples ``(N, C, h, w)`` of an expanded first-frame patch ``(C, H, W)`` or ``(1, C, H, W)``, with
    one :class:`SampleTransform` each; ``global_shift (dy, dx)`` is added to every sample's crop offset."""
    if patch.dim() == 3:
        patch = patch.unsqueeze(0)
    if patch.dim() != 4 or patch.shape[0] != 1:
        raise FusionAdapterError(f"patch must be (C, H, W) or (1, C, H, W), got {tuple(patch.shape)}")
    if not patch.is_floating_point():
        patch = patch.float()
    size = (int(sample_size[0]), int(sample_size[1]))
    if size[0] <= 0 or size[1] <= 0:
        raise FusionAdapterError(f"sample_size must be positive, got {sample_size}")
    gshift = (int(global_shift[0]), int(global_shift[1]))
    gen = _generator_or_default(generator)

    def total(shift: tuple[int, int]) -> tuple[int, int]:
        return shift[0] + gshift[0], shift[1] + gshift[1]

    samples: list[Tensor] = [_crop(patch, size, gshift)]
    transforms = [SampleTransform("identity", gshift)]

    for rel in params.relative_shift:
        shift = (math.trunc(rel[0] * size[0] / 2), math.trunc(rel[1] * size[1] / 2))
        samples.append(_crop(patch, size, total(shift)))
        transforms.append(SampleTransform("shift", total(shift), relative_shift=rel))

    # Random shifts are drawn in sample order (flip, blurs, rotations) so a seed fixes every sample.
    if params.fliplr:
        rnd = _random_shift(size, params.random_shift_factor, gen)
        samples.append(_crop(hflip(patch), size, total(rnd)))
        transforms.append(SampleTransform("fliplr", total(rnd), random_shift=rnd))

    for sigma in params.blur:
        rnd = _random_shift(size, params.random_shift_factor, gen)
        kernel = (2 * math.ceil(2 * sigma[0]) + 1, 2 * math.ceil(2 * sigma[1]) + 1)
        blurred = gaussian_blur2d(patch, kernel, sigma, border_type="replicate")
        samples.append(_crop(blurred, size, total(rnd)))
        transforms.append(SampleTransform("blur", total(rnd), sigma=sigma, random_shift=rnd))

    if params.rotate:
        angles = torch.tensor(params.rotate, dtype=patch.dtype, device=patch.device)
        rotated = rotate(patch.expand(len(params.rotate), -1, -1, -1), angles, mode="bilinear",
                         padding_mode="border", align_corners=True)
        for i, angle in enumerate(params.rotate):
            rnd = _random_shift(size, params.random_shift_factor, gen)
            samples.append(_crop(rotated[i:i + 1], size, total(rnd)))
            transforms.append(SampleTransform("rotate", total(rnd), angle=angle, random_shift=rnd))

    return torch.cat(samples), transforms


def feature_dropout(features: Tensor, num: int, prob: float, generator: torch.Generator | None = None) -> Tensor:
    """``num`` copies ``(num, C, h, w)`` of the first (identity) sample's features with whole channels dropped with
    probability ``prob`` and the kept ones scaled by ``1 / (1 - prob)``, as ``F.dropout2d`` in training mode."""
    if features.dim() != 4:
        raise FusionAdapterError(f"features must be (N, C, h, w), got {tuple(features.shape)}")
    if num < 0 or not 0.0 <= prob <= 1.0:
        raise FusionAdapterError(f"need num >= 0 and 0 <= prob <= 1, got num={num}, prob={prob}")
    first = features[:1]
    copies = first.expand(num, -1, -1, -1)
    if prob == 0.0 or num == 0:
        return copies.clone()
    if prob == 1.0:
        return torch.zeros_like(copies)
    gen = _generator_or_default(generator)
    draw = torch.rand(num, features.shape[1], 1, 1, generator=gen, device=gen.device)
    mask = (draw >= prob).to(device=features.device, dtype=features.dtype) / (1.0 - prob)
    return copies * mask
