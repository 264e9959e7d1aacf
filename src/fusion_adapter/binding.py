"""The tracker contract: what a tracker family tells the library, none of it tracker code.

A family registers one :class:`TrackerBinding` per network. The binding says where the hooks go
(``hook_spec``), what the fused features are (``feature_dim``, ``feature_stride``), how images are
normalised before the backbone (``normalization``), where training crops are cut (``crop``), how to
build the network, its online tracker and its training :class:`Objective`. The trainer, the tracker
pretraining, the runner and the demo read all of this from the binding and nothing else, so a new
family touches only its own folder.

A training batch (what :meth:`Objective.loss` receives) is a dict:

- ``train_images`` (num_train_frames, B, 3, S, S) and ``test_images`` (num_test_frames, B, 3, S, S):
  crops of S = ``crop.crop_size`` pixels, already normalised with the binding's ``normalization``
  (3 + C channels when the side branches read C aux channels of a second sensor: the objective passes
  them to the network whole, and the hooks split them before the backbone);
- ``train_boxes`` / ``test_boxes`` (frames, B, 4): the target boxes x, y, w, h in crop pixels;
- ``meta``: one dict per sample (dataset, sequence, frame indices) to name a failing batch.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import torch
from torch import nn

from .errors import FusionAdapterError, UnknownNameError
from .nn.normalization import head_feature_scale
from .spec import HookSpec

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
BATCH_KEYS = ("train_images", "test_images", "train_boxes", "test_boxes")
#: How the fused features are normalised: "l2" (InstanceL2Norm at feature_norm_scale) or "none" (raw features).
FEATURE_NORMS = ("l2", "none")


@dataclass(frozen=True)
class ImageNormalization:
    """Per-channel ``(x - mean) / std`` of RGB images in [0, 1]: the input a tracker's backbone expects."""

    mean: tuple[float, ...] = IMAGENET_MEAN
    std: tuple[float, ...] = IMAGENET_STD

    def __post_init__(self) -> None:
        mean, std = tuple(float(v) for v in self.mean), tuple(float(v) for v in self.std)
        if len(mean) != len(std) or not mean:
            raise FusionAdapterError(f"mean and std need one value per channel, got {mean} and {std}")
        if any(v <= 0 for v in std):
            raise FusionAdapterError(f"std values must be positive, got {std}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """Normalise images (..., C, H, W) with values in [0, 1]."""
        channels = len(self.mean)
        if images.dim() < 3 or images.shape[-3] != channels:
            raise FusionAdapterError(
                f"images to normalise must be (..., {channels}, H, W), got shape {tuple(images.shape)}"
            )
        mean = images.new_tensor(self.mean).view(channels, 1, 1)
        std = images.new_tensor(self.std).view(channels, 1, 1)
        return (images - mean) / std

    def stacked(self, images: torch.Tensor) -> torch.Tensor:
        """Normalise stacked images (..., 3 + C, H, W) in [0, 1]: the RGB channels as :meth:`__call__` does, the C
        aux channels of a second sensor left as they are (side branches normalise them their own way)."""
        channels = len(self.mean)
        if images.dim() < 3 or images.shape[-3] <= channels:
            return self(images)
        return torch.cat([self(images[..., :channels, :, :]), images[..., channels:, :, :]], dim=-3)


IMAGENET = ImageNormalization()


def label_sigma(output_sigma_factor: float, search_area_factor: float, feature_size: float) -> float:
    """Standard deviation of Gaussian target labels in feature cells (pytracking's convention).

    The factor is relative to the target's size; the crop holds ``search_area_factor`` target sizes
    on ``feature_size`` cells.
    """
    return output_sigma_factor / search_area_factor * feature_size


@dataclass(frozen=True)
class CropSettings:
    """Where training crops are cut: squares of ``search_area_factor`` times the (jittered) target size,
    resampled to ``crop_size`` pixels. Jitter per frame role (``"train"``/``"test"``): the box size is
    scaled by ``exp(N(0,1) * scale_jitter)`` and its centre moved uniformly within
    ``+-0.5 * center_jitter * sqrt(jittered area)`` (pytracking's convention); no jitter by default."""

    crop_size: int
    search_area_factor: float
    center_jitter: Mapping[str, float] = field(default_factory=lambda: {"train": 0.0, "test": 0.0})
    scale_jitter: Mapping[str, float] = field(default_factory=lambda: {"train": 0.0, "test": 0.0})

    def __post_init__(self) -> None:
        if int(self.crop_size) <= 0 or not self.search_area_factor > 0:
            raise FusionAdapterError(
                f"crop_size and search_area_factor must be positive, got {self.crop_size} and {self.search_area_factor}"
            )
        object.__setattr__(self, "crop_size", int(self.crop_size))
        for name in ("center_jitter", "scale_jitter"):
            value = dict(getattr(self, name))
            if set(value) != {"train", "test"}:
                raise FusionAdapterError(f"{name} needs exactly the keys 'train' and 'test', got {sorted(value)}")
            if any(v < 0 for v in value.values()):
                raise FusionAdapterError(f"{name} values must be >= 0, got {value}")
            object.__setattr__(self, name, {k: float(v) for k, v in value.items()})

    def label_sigma(self, output_sigma_factor: float, feature_size: int) -> float:
        """Gaussian label sigma in cells of a ``feature_size`` grid over this crop (see :func:`label_sigma`)."""
        return label_sigma(output_sigma_factor, self.search_area_factor, feature_size)


@runtime_checkable
class Objective(Protocol):
    """A tracker's training objective, as the trainer and the tracker pretraining use it.

    ``num_train_frames`` / ``num_test_frames``: frames per sequence in a batch (see the module
    docstring for the batch). ``targets(boxes)`` makes the labels/regression targets of crop-pixel
    boxes (frames, B, 4) on the network's output grid. ``loss(net, batch)`` runs the training pass of
    ``net`` (plain or a FusedModel) and returns named scalar tensors: ``"total"`` (the differentiable
    loss) and any components or statistics to log.
    """

    num_train_frames: int
    num_test_frames: int

    def targets(self, boxes: torch.Tensor) -> dict[str, torch.Tensor]: ...

    def loss(self, net: nn.Module, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]: ...


def check_batch(batch: Mapping[str, Any], objective: Objective, crop_size: int, who: str) -> None:
    """Raise naming the entry when ``batch`` does not hold the frames and crops ``objective`` wants."""
    missing = [k for k in BATCH_KEYS if k not in batch]
    if missing:
        raise UnknownNameError(f"{who}: the batch lacks {missing}; a training batch holds {list(BATCH_KEYS)}")
    for key, frames in (("train_images", objective.num_train_frames), ("test_images", objective.num_test_frames)):
        shape = tuple(batch[key].shape)
        if len(shape) != 5 or shape[0] != frames or shape[2] < 3 or shape[3:] != (crop_size, crop_size):
            raise FusionAdapterError(
                f"{who}: {key} must be ({frames}, B, 3 (+ aux channels), {crop_size}, {crop_size}), got {shape}"
            )
    for key, images in (("train_boxes", "train_images"), ("test_boxes", "test_images")):
        expected = tuple(batch[images].shape[:2]) + (4,)
        if tuple(batch[key].shape) != expected:
            raise FusionAdapterError(f"{who}: {key} must be {expected}, got {tuple(batch[key].shape)}")


@dataclass(frozen=True)
class TrackerBinding:
    """Everything the library needs to know about one tracker network (see the module docstring).

    ``build_network(checkpoint=None, **kwargs)`` returns the network (an nn.Module);
    ``tracker_factory(net, **params)`` an online tracker with ``initialize(image, box)`` /
    ``track(image) -> (box, score)``. ``objective`` (an :class:`Objective`) needs ``crop``.
    ``feature_norm`` says how the fused features are normalised, so that an adapter writes features
    the frozen head can read: ``"l2"`` (ToMP's and DiMP's head features end in InstanceL2Norm at
    ``feature_norm_scale``, pytracking's ``sqrt(1 / (C * k * k))`` for a k x k filter; None means
    ``sqrt(1 / C)``) or ``"none"`` (raw backbone features, ATOM's layer3, whose norm varies per image).
    :meth:`adapter_defaults` turns this into adapter options. Only the hook spec, the feature size and
    the builder are required, so that any module can be registered.
    """

    hook_spec: HookSpec
    feature_dim: int
    feature_stride: int
    build_network: Callable[..., nn.Module]
    tracker_factory: Callable[..., Any] | None = None
    objective: Objective | None = None
    crop: CropSettings | None = None
    normalization: ImageNormalization = IMAGENET
    feature_norm: str = "l2"
    feature_norm_scale: float | None = None
    description: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.hook_spec, HookSpec):
            raise TypeError(f"TrackerBinding.hook_spec must be a fa.HookSpec, got {type(self.hook_spec).__name__}")
        for name in ("feature_dim", "feature_stride"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise FusionAdapterError(f"TrackerBinding.{name} must be a positive int, got {value!r}")
        if not callable(self.build_network):
            raise TypeError("TrackerBinding.build_network must be callable (it returns the network module)")
        if self.tracker_factory is not None and not callable(self.tracker_factory):
            raise TypeError("TrackerBinding.tracker_factory must be callable (net, **params) -> online tracker")
        if self.feature_norm not in FEATURE_NORMS:
            raise FusionAdapterError(f"TrackerBinding.feature_norm must be one of {FEATURE_NORMS}, got {self.feature_norm!r}")
        if self.feature_norm == "none" and self.feature_norm_scale is not None:
            raise FusionAdapterError("TrackerBinding.feature_norm_scale applies to feature_norm='l2' only")
        if self.feature_norm_scale is not None and not self.feature_norm_scale > 0:
            raise FusionAdapterError(f"TrackerBinding.feature_norm_scale must be > 0, got {self.feature_norm_scale!r}")
        if not isinstance(self.normalization, ImageNormalization):
            raise TypeError("TrackerBinding.normalization must be a fa.ImageNormalization")
        if self.objective is not None:
            if not isinstance(self.objective, Objective):
                raise TypeError(
                    f"TrackerBinding.objective {type(self.objective).__name__} does not implement fa.Objective: it "
                    "needs num_train_frames, num_test_frames, targets(boxes) and loss(net, batch) -> dict with 'total'"
                )
            if not isinstance(self.crop, CropSettings):
                raise FusionAdapterError(
                    "a TrackerBinding with an objective needs crop=fa.CropSettings(...): where training crops are cut"
                )

    @property
    def output_norm_scale(self) -> float | None:
        """The InstanceL2Norm scale an adapter's output must have to stand in for the hooked features
        (None for raw features)."""
        if self.feature_norm == "none":
            return None
        return self.feature_norm_scale if self.feature_norm_scale is not None else head_feature_scale(self.feature_dim)

    def adapter_defaults(self) -> dict[str, Any]:
        """The adapter options this binding fixes: ``main_dim`` and the output normalisation."""
        defaults: dict[str, Any] = {"main_dim": self.feature_dim, "out_norm": self.feature_norm}
        if self.feature_norm == "l2":
            defaults["out_norm_scale"] = self.output_norm_scale
        return defaults

    @property
    def trainable(self) -> bool:
        """Whether the trainer and the tracker pretraining can train with this binding."""
        return self.objective is not None

    def require_objective(self, name: str | None = None) -> Objective:
        """The objective, or an error naming the binding when it has none."""
        if self.objective is None:
            raise FusionAdapterError(
                f"tracker {name or '(unnamed binding)'} has no training objective; register a binding with "
                "objective=... and crop=... to train with it"
            )
        return self.objective


def total_loss(losses: Mapping[str, torch.Tensor], who: str) -> torch.Tensor:
    """The ``"total"`` entry of an objective's loss dict, or an error naming the objective."""
    total = losses.get("total") if isinstance(losses, Mapping) else None
    if not isinstance(total, torch.Tensor) or total.numel() != 1:
        raise FusionAdapterError(
            f"{who}.loss(net, batch) must return a dict of scalar tensors with a 'total' entry, got "
            f"{type(losses).__name__}{' with keys ' + str(sorted(losses)) if isinstance(losses, Mapping) else ''}"
        )
    return total
