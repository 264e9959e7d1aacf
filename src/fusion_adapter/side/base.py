"""The side-branch contract: images in the tracker's normalisation -> feature map(s) with metadata.

A side branch is any ``nn.Module`` whose forward takes one image tensor and returns one feature map or a
list of them, and whose ``feature_info`` lists a :class:`FeatureInfo` (channels, stride) per output, so an
adapter sizes itself. What the tensor holds is the branch's ``side_input`` (absent means ``"rgb"``):

* ``"rgb"``: the tracker's RGB crops (B,3,H,W), normalised as the tracker normalises them (ImageNet
  mean/std for pytracking);
* ``"aux"``: the second sensor's channels of the same crops (B,C,H,W) (depth, thermal: the channels 3..
  of stacked H x W x (3 + C) frames), as uint8 / 255 in [0, 1] with holes 0 (see :data:`AUX_SCALE`);
* ``"both"``: the two concatenated, (B,3+C,H,W).

A branch that reads aux channels also declares how many (``aux_channels``) and of which sensor
(``aux_modality``: "depth", "thermal", ...), which the library checks against the frames it is given
(:mod:`fusion_adapter.sensor`). :class:`SideBranch`
implements the common part: it undoes the tracker's normalisation, applies the branch's own to the RGB
and the aux channels, optionally resizes with kornia, and keeps itself frozen.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import kornia
import torch
from torch import nn

from ..binding import IMAGENET_MEAN, IMAGENET_STD
from ..errors import ContractError, FusionAdapterError

SideInput = Literal["rgb", "aux", "both"]
SIDE_INPUTS: tuple[str, ...] = ("rgb", "aux", "both")
#: Aux channels reach the side branches as their uint8 values times this: [0, 1], holes (0) stay 0.
AUX_SCALE = 1.0 / 255.0


@dataclass(frozen=True)
class FeatureInfo:
    """One output of a side branch: its channel count and its stride w.r.t. the branch's input images."""

    channels: int
    stride: int
    name: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.channels, int) or self.channels <= 0:
            raise FusionAdapterError(f"FeatureInfo.channels must be a positive int, got {self.channels!r}")
        if not isinstance(self.stride, int) or self.stride <= 0:
            raise FusionAdapterError(f"FeatureInfo.stride must be a positive int, got {self.stride!r}")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (for adapter.json and reports)."""
        return asdict(self)


def _three(values: Sequence[float], what: str) -> tuple[float, float, float]:
    values = tuple(float(v) for v in values)
    if len(values) != 3:
        raise FusionAdapterError(f"{what} needs three values (one per RGB channel), got {values!r}")
    if what.endswith("std") and any(v <= 0 for v in values):
        raise FusionAdapterError(f"{what} values must be positive, got {values!r}")
    return values  # type: ignore[return-value]


class SideBranch(nn.Module):
    """Base class of built-in side branches: preprocessing, ``feature_info`` and freezing.

    ``tracker_mean``/``tracker_std``: the normalisation the tracker applied to its [0, 1] RGB images
    (undone here); ``mean``/``std``: the normalisation this branch's network expects (applied here);
    ``input_size``: resize the images to this (H, W) with kornia before the network (None keeps the
    tracker's size). ``side_input`` says what the branch reads (module docstring); a branch that reads
    ``aux_channels`` channels normalises them with its own ``aux_mean``/``aux_std`` (one value per
    channel, or one for all). Subclasses implement :meth:`forward_features` on the preprocessed images.
    """

    def __init__(
        self,
        feature_info: Sequence[FeatureInfo],
        *,
        tracker_mean: Sequence[float] = IMAGENET_MEAN,
        tracker_std: Sequence[float] = IMAGENET_STD,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        input_size: tuple[int, int] | None = None,
        side_input: SideInput = "rgb",
        aux_channels: int = 0,
        aux_mean: float | Sequence[float] = 0.0,
        aux_std: float | Sequence[float] = 1.0,
    ) -> None:
        super().__init__()
        self.side_input, self.aux_channels = check_side_input(side_input, aux_channels, type(self).__name__)
        infos = list(feature_info)
        if not infos or not all(isinstance(i, FeatureInfo) for i in infos):
            raise FusionAdapterError("a side branch declares at least one FeatureInfo(channels, stride) per output")
        self._feature_info = infos
        tracker_mean, tracker_std = _three(tracker_mean, "tracker_mean"), _three(tracker_std, "tracker_std")
        mean, std = _three(mean, "mean"), _three(std, "std")
        if input_size is not None:
            if len(input_size) != 2 or any(int(s) <= 0 for s in input_size):
                raise FusionAdapterError(f"input_size must be (height, width) with positive ints, got {input_size!r}")
            input_size = (int(input_size[0]), int(input_size[1]))
        self.input_size = input_size
        # own = (tracker * tracker_std + tracker_mean - mean) / std, folded into one affine map.
        scale = torch.tensor(tracker_std) / torch.tensor(std)
        shift = (torch.tensor(tracker_mean) - torch.tensor(mean)) / torch.tensor(std)
        self.register_buffer("_norm_scale", scale.view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_norm_shift", shift.view(1, 3, 1, 1), persistent=False)
        aux_mean_t = _per_channel(aux_mean, self.aux_channels, "aux_mean")
        aux_std_t = _per_channel(aux_std, self.aux_channels, "aux_std")
        if (aux_std_t <= 0).any():
            raise FusionAdapterError(f"aux_std values must be positive, got {aux_std!r}")
        if self.aux_channels:  # an RGB branch keeps exactly its tensors, so recorded frozen digests stay valid
            self.register_buffer("_aux_mean", aux_mean_t.view(1, -1, 1, 1), persistent=False)
            self.register_buffer("_aux_std", aux_std_t.view(1, -1, 1, 1), persistent=False)
        self._frozen = False

    @property
    def feature_info(self) -> list[FeatureInfo]:
        """Channels and stride of each output, in output order."""
        return list(self._feature_info)

    @property
    def frozen(self) -> bool:
        """True while the branch is frozen (the default): no gradients, always in eval mode."""
        return self._frozen

    def freeze(self) -> SideBranch:
        """Eval mode and requires_grad=False for every parameter; ``train()`` keeps it in eval mode."""
        self._frozen = True
        for parameter in self.parameters():
            parameter.requires_grad_(False)
        super().train(False)
        return self

    def unfreeze(self) -> SideBranch:
        """Make the branch trainable (for training the branch itself or end-to-end fine-tuning)."""
        self._frozen = False
        for parameter in self.parameters():
            parameter.requires_grad_(True)
        return self

    def train(self, mode: bool = True) -> SideBranch:
        """Like nn.Module.train, except that a frozen branch stays in eval mode."""
        return super().train(mode and not self._frozen)

    @property
    def input_channels(self) -> int:
        """Channels of the tensor :meth:`forward` takes: 3, ``aux_channels`` or both."""
        return input_channels(self)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """The branch's input (module docstring) -> this branch's normalisation and input size."""
        expected = self.input_channels
        if images.dim() != 4 or images.shape[1] != expected:
            raise FusionAdapterError(
                f"{type(self).__name__} (side_input={self.side_input!r}) expects (B, {expected}, H, W), "
                f"got {tuple(images.shape)}"
            )
        parts = []
        if self.side_input != "aux":
            rgb = images[:, :3]
            parts.append(rgb * self._norm_scale.to(rgb.dtype) + self._norm_shift.to(rgb.dtype))
        if self.side_input != "rgb":
            aux = images[:, -self.aux_channels:]
            parts.append((aux - self._aux_mean.to(aux.dtype)) / self._aux_std.to(aux.dtype))
        x = parts[0] if len(parts) == 1 else torch.cat(parts, 1)
        if self.input_size is not None and tuple(x.shape[-2:]) != self.input_size:
            x = kornia.geometry.transform.resize(x, self.input_size, interpolation="bilinear", antialias=True)
        return x

    def forward_features(self, x: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        """The network on preprocessed images; one tensor or one per ``feature_info`` entry."""
        raise NotImplementedError

    def forward(self, images: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        """Feature map(s) of the tracker's images: one tensor, or a list when several are declared."""
        return self.forward_features(self.preprocess(images))


def _per_channel(value: float | Sequence[float], channels: int, what: str) -> torch.Tensor:
    values = [float(value)] * max(channels, 1) if isinstance(value, (int, float)) else [float(v) for v in value]
    if channels and len(values) != channels:
        raise FusionAdapterError(f"{what} needs one value or one per aux channel ({channels}), got {value!r}")
    return torch.tensor(values)


def check_side_input(side_input: str, aux_channels: int, name: str) -> tuple[str, int]:
    """Validated (side_input, aux_channels) of a branch named ``name``: aux channels exactly when it reads them."""
    if side_input not in SIDE_INPUTS:
        raise FusionAdapterError(f"{name}: side_input must be one of {SIDE_INPUTS}, got {side_input!r}")
    if not isinstance(aux_channels, int) or aux_channels < 0:
        raise FusionAdapterError(f"{name}: aux_channels must be a non-negative int, got {aux_channels!r}")
    if (side_input == "rgb") != (aux_channels == 0):
        raise FusionAdapterError(
            f"{name}: side_input={side_input!r} with aux_channels={aux_channels}; a branch reads aux channels "
            "(side_input 'aux' or 'both', aux_channels >= 1) or none (side_input 'rgb', aux_channels 0)"
        )
    return side_input, aux_channels


def side_input_of(side: nn.Module) -> tuple[str, int]:
    """What a branch reads: (side_input, aux_channels); a module that declares nothing reads RGB."""
    return check_side_input(
        getattr(side, "side_input", "rgb"), getattr(side, "aux_channels", 0), type(side).__name__
    )


def input_channels(side: nn.Module) -> int:
    """Channels of the tensor a branch's forward takes."""
    side_input, aux = side_input_of(side)
    return {"rgb": 3, "aux": aux, "both": 3 + aux}[side_input]


def aux_channels_of(sides: nn.Module | Iterable[nn.Module]) -> int:
    """The aux channels the branches read (0 when all read RGB); branches that read aux must agree on it."""
    modules = [sides] if isinstance(sides, nn.Module) else list(sides)
    counts = {side_input_of(side)[1] for side in modules} - {0}
    if len(counts) > 1:
        raise ContractError(
            f"side branches read different numbers of aux channels {sorted(counts)}; stacked frames carry one set "
            "(H x W x (3 + C)): use branches that agree on C"
        )
    return counts.pop() if counts else 0


def aux_modality_of(sides: nn.Module | Iterable[nn.Module]) -> str | None:
    """The modality (``aux_modality``: "depth", "thermal", ...) the branches that read aux channels declare; None
    when none reads them or none declares it. Branches that declare two modalities are refused."""
    modules = [sides] if isinstance(sides, nn.Module) else list(sides)
    declared = {getattr(side, "aux_modality", None) for side in modules if side_input_of(side)[1]} - {None}
    if len(declared) > 1:
        raise ContractError(
            f"side branches read aux channels of different sensors {sorted(declared)}; stacked frames carry one "
            "second sensor: use branches of one modality"
        )
    return declared.pop() if declared else None


def feature_info_of(side: nn.Module) -> list[FeatureInfo]:
    """The declared outputs of a side branch as :class:`FeatureInfo` records.

    Accepts this library's records, timm's forms (a list of dicts with ``num_chs``/``reduction``/
    ``module``, or a ``FeatureInfo``-like object with ``channels()`` and ``reduction()`` methods) and
    any objects or dicts with ``channels`` and ``stride``.
    """
    info = getattr(side, "feature_info", None)
    if info is None:
        raise TypeError(
            f"{type(side).__name__} declares no feature_info; wrap it with "
            "fa.side_branches.create('module', module=..., channels=C, stride=S)"
        )
    if callable(getattr(info, "channels", None)) and callable(getattr(info, "reduction", None)):
        return [FeatureInfo(int(c), int(r)) for c, r in zip(info.channels(), info.reduction())]
    records = [info] if isinstance(info, (FeatureInfo, dict)) else list(info)
    result = []
    for record in records:
        if isinstance(record, FeatureInfo):
            result.append(record)
            continue
        get = record.get if isinstance(record, dict) else lambda key, r=record: getattr(r, key, None)
        channels = get("channels") if get("channels") is not None else get("num_chs")
        stride = get("stride") if get("stride") is not None else get("reduction")
        if channels is None or stride is None:
            raise FusionAdapterError(
                f"{type(side).__name__}.feature_info entry {record!r} needs channels and stride (timm: num_chs and "
                "reduction)"
            )
        name = get("name") if get("name") is not None else get("module")
        result.append(FeatureInfo(int(channels), int(stride), str(name or "")))
    return result


def side_dims(sides: nn.Module | Iterable[nn.Module]) -> tuple[int, ...]:
    """Channels of every side token, branches in order and each branch's outputs in order.

    Use it to size an adapter: ``FeatureFusionAdapter(main_dim, side_dims(sides))``.
    """
    modules = [sides] if isinstance(sides, nn.Module) else list(sides)
    return tuple(info.channels for side in modules for info in feature_info_of(side))


def declared_side_dims(sides: nn.Module | Iterable[nn.Module]) -> tuple[int, ...] | None:
    """:func:`side_dims` when every branch declares ``feature_info``, else None (plain modules declare nothing)."""
    modules = [sides] if isinstance(sides, nn.Module) else list(sides)
    if any(getattr(side, "feature_info", None) is None for side in modules):
        return None
    return side_dims(modules)


def branch_input(side: nn.Module, images: torch.Tensor, aux: torch.Tensor | None, name: str) -> torch.Tensor:
    """The tensor ``side`` reads (module docstring) from the tracker's RGB ``images`` and the crops' ``aux``."""
    side_input, channels = side_input_of(side)
    if side_input == "rgb":
        return images
    if aux is None or aux.shape[1] != channels:
        found = "no aux channels" if aux is None else f"{aux.shape[1]} aux channels"
        raise ContractError(
            f"{name} reads {channels} aux channel(s) (side_input={side_input!r}) but the images carry {found}; feed "
            f"stacked frames H x W x (3 + {channels}) (fa.data.load_depthtrack and the other second-sensor readers "
            "make them) through a tracker that crops all channels, or use a branch that reads RGB"
        )
    return aux if side_input == "aux" else torch.cat([images, aux.to(images.dtype)], 1)


def run_sides(
    sides: nn.Module | Iterable[nn.Module], images: torch.Tensor, aux: torch.Tensor | None = None
) -> list[torch.Tensor]:
    """Every side feature map for ``images`` (and the crops' ``aux`` channels), in the order of :func:`side_dims`.

    Each branch gets what its ``side_input`` says and returns one (B,C,h,w) map or a list of them, one per
    image, and as many as its ``feature_info`` declares (a branch without ``feature_info`` may return any number).
    """
    modules = [sides] if isinstance(sides, nn.Module) else list(sides)
    features: list[torch.Tensor] = []
    for index, side in enumerate(modules):
        name = f"side branch {index} ({type(side).__name__})"
        out = side(branch_input(side, images, aux, name))
        maps = [out] if isinstance(out, torch.Tensor) else list(out) if isinstance(out, (list, tuple)) else None
        if maps is None or not all(isinstance(m, torch.Tensor) and m.dim() == 4 for m in maps):
            raise ContractError(f"{name} must return a (B,C,h,w) tensor or a list of them, got {type(out).__name__}")
        for m in maps:
            if m.shape[0] != images.shape[0]:
                raise ContractError(
                    f"{name} returned batch {m.shape[0]} for {images.shape[0]} images; it must return one map per image"
                )
        if getattr(side, "feature_info", None) is not None and len(maps) != len(feature_info_of(side)):
            raise ContractError(
                f"{name} returned {len(maps)} feature maps but declares {len(feature_info_of(side))} in "
                "feature_info; make them agree"
            )
        features.extend(maps)
    return features
