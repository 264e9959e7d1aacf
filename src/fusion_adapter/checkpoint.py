"""Adapter-only checkpoints: ``adapter.safetensors`` (weights) + ``adapter.json`` (what they are).

The JSON records the library version, the adapter's config, the tracker binding and hook spec it was
made for, the side branch, and free-form training information, plus the weights' SHA-256 so that a
truncated or corrupted weight file is refused (a description without it loads only with
``verify=False``); weights holding NaN or Inf are refused whatever the checksum says. Both files are
written to temporary files first and then renamed into place, the JSON last, so a full disk never
leaves a half-written file and a directory never pairs a description with weights it does not
describe. Nothing is ever unpickled.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors_bytes
from safetensors.torch import save as save_safetensors_bytes
from torch import nn

from . import __version__
from .adapter import AdapterConfig, FeatureFusionAdapter
from .errors import FusionAdapterError, MissingFileError
from .fileio import atomic_write_files
from .registry import TrackerBinding, resolve_binding
from .spec import HookSpec
from .state_dict import combined_digest, frozen_part_checksums

if TYPE_CHECKING:
    from .attach import FusedModel

FORMAT_NAME = "fusion-adapter"
FORMAT_VERSION = 1
WEIGHTS_FILE = "adapter.safetensors"
CONFIG_FILE = "adapter.json"


@dataclass
class AdapterInfo:
    """What adapter.json says about an adapter besides its weights."""

    config: AdapterConfig
    library_version: str
    tracker: str | None = None
    hook_spec: HookSpec | None = None
    feature_dim: int | None = None
    sides: list[dict[str, Any]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @property
    def side(self) -> str | None:
        """The registry name of the side branch (one branch; None when it was not made by the registry)."""
        return self.sides[0].get("name") if len(self.sides) == 1 else None

    @property
    def side_config(self) -> dict[str, Any] | None:
        """The settings the side branch was created with (one branch; None when they are not plain data)."""
        return self.sides[0].get("config") if len(self.sides) == 1 else None


def side_record(branch: nn.Module) -> dict[str, Any]:
    """How to rebuild ``branch``: its registry name and settings (stamped by ``fa.side_branches.create``)
    and its class; name and config are None for a branch made otherwise."""
    spec = getattr(branch, "side_branch_spec", None) or {}
    return {
        "name": spec.get("name"),
        "config": spec.get("config"),
        "class": f"{type(branch).__module__}.{type(branch).__qualname__}",
    }


def save_adapter(
    directory: str | os.PathLike,
    adapter: FeatureFusionAdapter,
    *,
    tracker: str | TrackerBinding | None = None,
    side: nn.Module | Sequence[nn.Module] | None = None,
    **extra: Any,
) -> Path:
    """Write the adapter's weights and description to ``directory``; returns the directory.

    ``tracker`` is the binding name the adapter was trained for (its hook spec and feature size are
    recorded); ``side`` the side branch module(s) it fuses: each records its registry name and the
    settings it was created with (``fa.side_branches.create`` stamps them), so that
    :func:`load_fused` rebuilds the same branch; ``extra`` any JSON-serialisable training information.
    """
    if not isinstance(adapter, FeatureFusionAdapter):
        raise TypeError(f"save_adapter saves a fa.FeatureFusionAdapter, got {type(adapter).__name__}")
    if isinstance(side, str):
        raise TypeError(
            f"save_adapter(side={side!r}): pass the side-branch module itself (from fa.side_branches.create); "
            "it records its name and the settings it was built with"
        )
    branches = [] if side is None else [side] if isinstance(side, nn.Module) else list(side)
    directory = Path(directory)
    tracker_name = tracker if isinstance(tracker, str) else None
    binding = resolve_binding(tracker) if tracker is not None else None
    state = {k: v.detach().contiguous().cpu() for k, v in adapter.state_dict().items()}
    weights = save_safetensors_bytes(state, metadata={"format": FORMAT_NAME})
    description = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "library_version": __version__,
        "adapter": adapter.config.to_dict(),
        "tracker": None if binding is None else {
            "name": tracker_name,
            "hook_spec": binding.hook_spec.to_dict(),
            "feature_dim": binding.feature_dim,
            "feature_stride": binding.feature_stride,
        },
        "side": None if not branches else side_record(branches[0]) if len(branches) == 1 else [
            side_record(b) for b in branches
        ],
        "weights_sha256": hashlib.sha256(weights).hexdigest(),
        "extra": extra,
    }
    try:
        text = json.dumps(description, indent=2, sort_keys=True)
    except TypeError as exc:
        raise TypeError(f"save_adapter: extra information must be JSON-serialisable ({exc})") from None
    atomic_write_files([(directory / WEIGHTS_FILE, weights), (directory / CONFIG_FILE, (text + "\n").encode())])
    return directory


def load_adapter(
    directory: str | os.PathLike,
    *,
    tracker: str | None = None,
    map_location: str | torch.device = "cpu",
    verify: bool = True,
) -> tuple[FeatureFusionAdapter, AdapterInfo]:
    """Rebuild an adapter from ``directory`` and load its weights strictly.

    Refuses a missing, truncated or corrupted weight file, a description without the weights' checksum
    (unless ``verify=False``, which skips the checksum), weights holding NaN/Inf, a description from a
    newer format, weights that do not match the recorded architecture, and (when ``tracker`` is given)
    an adapter made for another tracker. The returned adapter carries ``checkpoint_info`` so that
    ``fa.attach`` can check it.
    """
    directory = Path(directory)
    config_path, weights_path = directory / CONFIG_FILE, directory / WEIGHTS_FILE
    for path in (config_path, weights_path):
        if not path.is_file():
            raise MissingFileError(
                f"{path} does not exist; an adapter directory holds {CONFIG_FILE} and {WEIGHTS_FILE}"
            )
    try:
        description = json.loads(config_path.read_text())
    except json.JSONDecodeError as exc:
        raise FusionAdapterError(f"{config_path} is not valid JSON ({exc}); the checkpoint is damaged") from None
    if description.get("format") != FORMAT_NAME:
        raise FusionAdapterError(
            f"{config_path} is not a fusion-adapter description (format={description.get('format')!r})"
        )
    version = int(description.get("format_version", 0))
    if version > FORMAT_VERSION:
        raise FusionAdapterError(
            f"{config_path} was written by fusion-adapter {description.get('library_version')} in format version "
            f"{version}; this fusion-adapter ({__version__}) reads up to {FORMAT_VERSION}: upgrade fusion-adapter"
        )
    weights = weights_path.read_bytes()
    expected = description.get("weights_sha256")
    if verify:
        if not expected:
            raise FusionAdapterError(
                f"{config_path} records no weights_sha256, so {WEIGHTS_FILE} cannot be checked for truncation or "
                "corruption; save the adapter again with fa.save_adapter, or load it unchecked with "
                "fa.load_adapter(..., verify=False) if you trust the files"
            )
        if hashlib.sha256(weights).hexdigest() != expected:
            raise FusionAdapterError(
                f"{weights_path} does not match the checksum recorded in {CONFIG_FILE}: the file is truncated or "
                "corrupted, or the two files come from different saves; copy (or save) the adapter again"
            )
    try:
        state = load_safetensors_bytes(weights)
    except (SafetensorError, ValueError) as exc:
        raise FusionAdapterError(f"{weights_path} is not a readable safetensors file ({exc}); copy it again") from None
    broken = sorted(k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all()))
    if broken:
        raise FusionAdapterError(
            f"{weights_path} holds NaN/Inf values in {', '.join(broken[:5])}{' ...' if len(broken) > 5 else ''}: "
            "an adapter trained into non-finite weights (or a damaged file) would fuse garbage; use an earlier "
            "checkpoint, or train again with a lower learning rate"
        )
    config = AdapterConfig.from_dict(description["adapter"])
    adapter = FeatureFusionAdapter.from_config(config)
    missing, unexpected = _compare_keys(adapter.state_dict(), state)
    if missing or unexpected:
        raise FusionAdapterError(
            f"{weights_path} does not fit the adapter described in {CONFIG_FILE}: "
            f"missing {missing or 'none'}, unexpected {unexpected or 'none'}"
        )
    adapter.load_state_dict(state, strict=True)
    adapter.to(map_location)
    recorded_tracker = description.get("tracker") or {}
    recorded_side = description.get("side") or []
    info = AdapterInfo(
        config=config,
        library_version=description.get("library_version", "unknown"),
        tracker=recorded_tracker.get("name"),
        hook_spec=HookSpec.from_dict(recorded_tracker["hook_spec"]) if recorded_tracker.get("hook_spec") else None,
        feature_dim=recorded_tracker.get("feature_dim"),
        sides=[recorded_side] if isinstance(recorded_side, dict) else list(recorded_side),
        extra=description.get("extra", {}),
        path=directory,
    )
    if tracker is not None and info.tracker is not None and info.tracker != tracker:
        raise FusionAdapterError(f"{directory} holds an adapter for tracker {info.tracker!r}, not {tracker!r}")
    adapter.checkpoint_info = info
    return adapter, info


def load_fused(
    directory: str | os.PathLike,
    *,
    net: torch.nn.Module | None = None,
    side: torch.nn.Module | list[torch.nn.Module] | None = None,
    verify: bool = True,
    precision: str = "fp32",
    autocast_tracker: bool = False,
    **network_kwargs: Any,
) -> FusedModel:
    """Rebuild a whole fused tracker from an adapter directory: network, side branch, adapter, hooks.

    The network comes from the recorded tracker binding (``network_kwargs``, e.g. ``checkpoint=`` or
    ``pretrained=True``, go to its builder) unless ``net`` is given; the side branch is recreated from
    its recorded registry name and config unless ``side`` is given. ``verify`` goes to :func:`load_adapter`;
    ``precision`` and ``autocast_tracker`` to :func:`fa.attach <fusion_adapter.attach.attach>`. With ``verify``
    the frozen network and side branches must be the very ones the adapter was trained with (the digest its
    training recorded), so that a forgotten ``pretrained=True`` or a wrong checkpoint never fuses silently.
    """
    from .attach import attach
    from .precision import check_precision
    from .registry import TRACKERS

    check_precision(precision)  # before anything is loaded
    adapter, info = load_adapter(directory, verify=verify)
    given_net = net
    if net is None:
        if info.tracker is None:
            raise FusionAdapterError(
                f"{directory} records no tracker binding; pass net= (and attach with its HookSpec)"
            )
        net = TRACKERS.create(info.tracker, **network_kwargs)
    if side is None:
        if not info.sides:
            raise FusionAdapterError(
                f"{directory} records no side branch; pass side= (the module the adapter was trained with)"
            )
        side = [_rebuild_side(record, directory) for record in info.sides]
    if verify:
        _check_frozen_parts(info, net, side, directory, net_given=given_net is not None)
    options = {"precision": precision, "autocast_tracker": autocast_tracker}
    if info.tracker is not None:
        return attach(net, adapter, side, tracker=info.tracker, **options)
    if info.hook_spec is None:
        raise FusionAdapterError(
            f"{directory} records neither a tracker nor a hook spec; attach it yourself with fa.attach"
        )
    return attach(net, adapter, side, spec=info.hook_spec, **options)


def _check_frozen_parts(
    info: AdapterInfo, net: nn.Module, side: nn.Module | list[nn.Module], directory: str | os.PathLike, net_given: bool,
) -> None:
    """Refuse a network or side branches whose frozen weights differ from those the adapter was trained on."""
    recorded = info.extra.get("frozen_sha256")
    if not recorded:
        return  # adapters saved outside the trainer record no digest
    steps = (info.extra.get("recipe") or {}).get("steps") or []
    finetuned = sorted({path for step in steps for path in step.get("finetune", [])})
    found = combined_digest(frozen_part_checksums(net, side, finetuned))
    if found != recorded:
        source = "the net= you passed" if net_given else f"the {info.tracker} network built from the arguments given"
        raise FusionAdapterError(
            f"{directory}: the frozen tracker and side branch weights (digest {found[:12]}) are not the ones this "
            f"adapter was trained with (digest {recorded[:12]}); {source} differs. Build the network the run used "
            "(pretrained=True for the bundled tiny trackers, or checkpoint=PATH), pass net=/side= with those weights, "
            "or verify=False to fuse anyway"
        )


def _rebuild_side(record: dict[str, Any], directory: str | os.PathLike) -> nn.Module:
    """The side branch an adapter.json record describes, built again through the registry."""
    from .registry import SIDE_BRANCHES

    if record.get("name") is None or record.get("config") is None:
        raise FusionAdapterError(
            f"{directory} records a side branch ({record.get('class', 'unknown class')}) that fa.side_branches.create "
            "cannot rebuild (it was not made by the registry, or with settings that are not plain data); pass side= "
            "(the module the adapter was trained with)"
        )
    return SIDE_BRANCHES.create(record["name"], **record["config"])


def _compare_keys(expected: dict[str, torch.Tensor], found: dict[str, torch.Tensor]) -> tuple[list[str], list[str]]:
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    mismatched = [
        f"{k} {tuple(found[k].shape)} != {tuple(expected[k].shape)}"
        for k in sorted(set(expected) & set(found))
        if found[k].shape != expected[k].shape
    ]
    return missing, unexpected + mismatched
