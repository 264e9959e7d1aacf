"""The side-branch contract: what a side branch declares and how the library runs it (core; no branch in here).

A side branch is any ``nn.Module`` whose forward takes one image tensor and returns one feature map or a
list of them, and whose ``feature_info`` lists a :class:`FeatureInfo` (channels, stride) per output, so an
adapter sizes itself (timm's forms are accepted too). What the tensor holds is the branch's ``side_input``
(absent means ``"rgb"``):

* ``"rgb"``: the tracker's RGB crops (B,3,H,W), normalised as the tracker normalises them (ImageNet
  mean/std for pytracking);
* ``"aux"``: the second sensor's channels of the same crops (B,C,H,W) (depth, thermal: the channels 3..
  of stacked H x W x (3 + C) frames), as uint8 / 255 in [0, 1] with holes 0 (see :data:`AUX_SCALE`);
* ``"both"``: the two concatenated, (B,3+C,H,W).

A branch that reads aux channels also declares how many (``aux_channels``) and of which sensor
(``aux_modality``: "depth", "thermal", ...), which the library checks against the frames it is given
(:mod:`fusion_adapter.sensor`). ``fa.attach``, ``FusedFeaturePath`` and the trainer read declarations and
run branches with the functions here; the built-in branches, and :class:`~fusion_adapter.side.SideBranch`
(their common base), live in :mod:`fusion_adapter.side`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any, Literal

import torch
from torch import nn

from .errors import ContractError, FusionAdapterError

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
