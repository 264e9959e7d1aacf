"""The saved-adapter format: one folder, written by one function and read by one loader.

A folder holds ``adapter.safetensors`` (the adapter's weights), ``adapter.json`` (what they are) and, for an
adapter trained with tracker modules end to end (``modules_to_save``), ``finetuned.safetensors`` (those
modules' trained weights). ``FusedModel.save(dir)`` writes everything :func:`load_fused` needs to rebuild
the same fused tracker; :func:`save_adapter` writes an adapter alone, as a user's own training loop makes it.

adapter.json (format 2) holds typed fields, each written and read here and nowhere else:

- ``adapter``: the :class:`~fusion_adapter.AdapterConfig`;
- ``tracker``: the binding's name, hook spec and feature size (or null);
- ``side``: one record per side branch (registry name, settings, class), so the branches can be rebuilt;
- ``precision``: what the adapter and side branches were trained in, as asked (``fp32``, ``bf16``, ``auto``);
- ``frozen_sha256``: the digest of the frozen tracker and side weights, which :func:`load_fused` checks;
- ``finetuned``: the modules trained end to end and the checksum of their weight file (or null);
- ``sensor``: the second sensor the adapter was trained on (modality, channels, preparation, bit depth; null
  for RGB), which tracking checks frames against (:mod:`fusion_adapter.sensor`);
- ``weights_sha256``: the checksum of ``adapter.safetensors``;
- ``adapter_sha256``: the adapter's identity, one digest over all of the above, so that an edit to any
  setting that changes the adapter's output (``nhead``, ``side_only``, ...) is refused on load and two
  different adapters never share an identity in a results record;
- ``training``: free-form information of the run (recipe, losses, history), not part of the identity.

Format 1 folders (earlier releases: typed settings under free-form ``extra``) still load; their settings
carry no checksum, which a :class:`FormatWarning` says. Every file is written to a temporary file first and
renamed into place, ``adapter.json`` last, so a full disk never leaves half a file and a folder never pairs
a description with weights it does not describe. Nothing is ever unpickled.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors_bytes
from safetensors.torch import save as save_safetensors_bytes
from torch import nn

from ._version import __version__
from .adapter import AdapterConfig, FeatureFusionAdapter
from .errors import FusionAdapterError, MissingFileError
from .fileio import atomic_write_files
from .registry import TrackerBinding, resolve_binding
from .spec import HookSpec
from .state_dict import combined_digest, frozen_part_checksums

if TYPE_CHECKING:
    from .attach import FusedModel

FORMAT_NAME = "fusion-adapter"
FORMAT_VERSION = 2
WEIGHTS_FILE = "adapter.safetensors"
CONFIG_FILE = "adapter.json"
FINETUNED_FILE = "finetuned.safetensors"
#: The typed fields of adapter.json that its identity (``adapter_sha256``) covers.
IDENTITY_FIELDS = (
    "adapter", "tracker", "side", "precision", "frozen_sha256", "finetuned", "sensor", "weights_sha256",
)  # fmt: skip


class AdapterFileError(FusionAdapterError):
    """An adapter folder whose files are missing, damaged, edited or from a newer release."""


class FormatWarning(UserWarning):
    """An adapter folder of an older format: it loads, and the warning says what could not be checked."""


class EarlierWeightsWarning(UserWarning):
    """An adapter trained on an earlier release of a bundled network's weights: it fuses with that release."""


@dataclass(frozen=True)
class FinetunedWeights:
    """Tracker modules trained end to end with the adapter (dotted paths) and their weight file's checksum
    (None in format 1 folders, which recorded none)."""

    modules: tuple[str, ...]
    sha256: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"modules": list(self.modules), "file": FINETUNED_FILE, "sha256": self.sha256}


@dataclass
class AdapterInfo:
    """What adapter.json says about an adapter besides its weights (see the module docstring)."""

    config: AdapterConfig
    library_version: str
    tracker: str | None = None
    hook_spec: HookSpec | None = None
    feature_dim: int | None = None
    sides: list[dict[str, Any]] = field(default_factory=list)
    precision: str | None = None
    frozen_sha256: str | None = None
    finetuned: FinetunedWeights | None = None
    sensor: dict[str, Any] | None = None
    weights_sha256: str | None = None
    adapter_sha256: str | None = None
    training: dict[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION
    path: Path | None = None

    @property
    def side_name(self) -> str | None:
        """The registry name of the side branch (one branch; None when it was not made by the registry)."""
        return self.sides[0].get("name") if len(self.sides) == 1 else None

    @property
    def side(self) -> str | None:
        """Deprecated name of :attr:`side_name` (``side`` is a branch module everywhere else)."""
        warnings.warn("AdapterInfo.side is deprecated; use AdapterInfo.side_name", DeprecationWarning, stacklevel=2)
        return self.side_name

    @property
    def side_config(self) -> dict[str, Any] | None:
        """The settings the side branch was created with (one branch; None when they are not plain data)."""
        return self.sides[0].get("config") if len(self.sides) == 1 else None

    @property
    def extra(self) -> dict[str, Any]:
        """The run's free-form information (:attr:`training`; the name of format 1)."""
        return self.training


def side_record(branch: nn.Module) -> dict[str, Any]:
    """How to rebuild ``branch``: its registry name and settings (stamped by ``fa.side_branches.create``)
    and its class; name and config are None for a branch made otherwise."""
    spec = getattr(branch, "side_branch_spec", None) or {}
    return {
        "name": spec.get("name"),
        "config": spec.get("config"),
        "class": f"{type(branch).__module__}.{type(branch).__qualname__}",
    }


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _canonical(value: Any) -> bytes:
    return json.dumps(value, sort_keys=True, separators=(",", ":")).encode()


def identity_of(description: Mapping[str, Any]) -> str:
    """The adapter's identity: SHA-256 over the typed fields of its description (:data:`IDENTITY_FIELDS`)."""
    return _sha256(_canonical({key: description.get(key) for key in IDENTITY_FIELDS}))


def _adapter_weights(adapter: FeatureFusionAdapter) -> bytes:
    state = {k: v.detach().contiguous().cpu() for k, v in adapter.state_dict().items()}
    return save_safetensors_bytes(state, metadata={"format": FORMAT_NAME})


def adapter_identity(adapter: FeatureFusionAdapter, tracker: str | TrackerBinding | None = None,
                     side: nn.Module | Sequence[nn.Module] | None = None) -> str:
    """The identity the adapter would have if saved now with ``tracker`` and ``side`` (no training record):
    what results records name an adapter made in memory by."""
    return identity_of(_description(adapter, _adapter_weights(adapter), tracker, _branches(side)))


def fused_identity(fused: FusedModel) -> str:
    """The identity results records name a fused model's adapter by: its folder's ``adapter_sha256`` while the
    adapter (and fine-tuned) weights are still the file's, else the identity :meth:`FusedModel.save` would record
    now (without the frozen-part digest, which costs a pass over the whole tracker)."""
    weights = _adapter_weights(fused.adapter)
    finetuned_file = _tuned_file(fused)
    info = getattr(fused.adapter, "checkpoint_info", None)
    tuned_sha = None if finetuned_file is None else _sha256(finetuned_file)
    if info is not None and info.weights_sha256 == _sha256(weights):
        if (info.finetuned.sha256 if info.finetuned is not None else None) == tuned_sha:
            return info.adapter_sha256
    description = _description(
        fused.adapter, weights, fused.tracker_name or fused.binding, list(fused.side), spec=fused.spec,
        precision=fused.precision.requested, sensor=fused.sensor,
        finetuned=None if tuned_sha is None else FinetunedWeights(fused.modules_to_save, tuned_sha),
    )  # fmt: skip
    return description["adapter_sha256"]


def _tuned_file(fused: FusedModel) -> bytes | None:
    """The bytes of ``finetuned.safetensors`` for the fused model's ``modules_to_save`` (None when it has none)."""
    tuned = {name: p.detach().contiguous().cpu() for name, p in fused.tuned_parameters().items()}
    return save_safetensors_bytes(tuned) if tuned else None


def _branches(side: nn.Module | Sequence[nn.Module] | None) -> list[nn.Module]:
    if isinstance(side, str):
        raise TypeError(
            f"side={side!r}: pass the side-branch module itself (from fa.side_branches.create); it records its "
            "name and the settings it was built with"
        )
    return [] if side is None else [side] if isinstance(side, nn.Module) else list(side)


def _description(
    adapter: FeatureFusionAdapter,
    weights: bytes,
    tracker: str | TrackerBinding | None,
    branches: list[nn.Module],
    *,
    spec: HookSpec | None = None,
    precision: str | None = None,
    frozen_sha256: str | None = None,
    finetuned: FinetunedWeights | None = None,
    sensor: Mapping[str, Any] | None = None,
    training: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The description of a save: ``tracker`` (a binding or its name) records its hook spec and feature size;
    without one, ``spec`` (the hook spec a model was attached with) is recorded alone."""
    binding = resolve_binding(tracker) if tracker is not None else None
    if binding is not None:
        recorded_tracker = {
            "name": tracker if isinstance(tracker, str) else None,
            "hook_spec": binding.hook_spec.to_dict(),
            "feature_dim": binding.feature_dim,
            "feature_stride": binding.feature_stride,
        }
    elif spec is not None:
        recorded_tracker = {"name": None, "hook_spec": spec.to_dict(), "feature_dim": adapter.config.main_dim}
    else:
        recorded_tracker = None
    description = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "library_version": __version__,
        "adapter": adapter.config.to_dict(),
        "tracker": recorded_tracker,
        "side": [side_record(b) for b in branches],
        "precision": precision,
        "frozen_sha256": frozen_sha256,
        "finetuned": None if finetuned is None else finetuned.to_dict(),
        "sensor": None if sensor is None else dict(sensor),
        "weights_sha256": _sha256(weights),
        "training": dict(training or {}),
    }
    description["adapter_sha256"] = identity_of(description)
    return description


def _write(directory: Path, weights: bytes, description: dict[str, Any], finetuned: bytes | None) -> Path:
    """The folder's files, adapter.json last; a fine-tuned weight file of an earlier save goes once the new
    description (which does not cover it) is in place."""
    try:
        text = json.dumps(description, indent=2, sort_keys=True)
    except TypeError as exc:
        raise TypeError(f"the training information saved with an adapter must be JSON-serialisable ({exc})") from None
    files = [(directory / FINETUNED_FILE, finetuned)] if finetuned is not None else []
    files += [(directory / WEIGHTS_FILE, weights), (directory / CONFIG_FILE, (text + "\n").encode())]
    atomic_write_files(files)
    if finetuned is None:
        (directory / FINETUNED_FILE).unlink(missing_ok=True)
    return directory


def save_adapter(
    directory: str | os.PathLike,
    adapter: FeatureFusionAdapter,
    *,
    tracker: str | TrackerBinding | None = None,
    side: nn.Module | Sequence[nn.Module] | None = None,
    **training: Any,
) -> Path:
    """Write the adapter's weights and description to ``directory``; returns the directory.

    ``tracker`` is the binding name the adapter was trained for (its hook spec and feature size are
    recorded); ``side`` the side branch module(s) it fuses: each records its registry name and the
    settings it was created with (``fa.side_branches.create`` stamps them), so that :func:`load_fused`
    rebuilds the same branch; ``training`` any JSON-serialisable information about the run. A fused model's
    :meth:`~fusion_adapter.FusedModel.save` records more (precision, frozen-part digest, fine-tuned modules).
    """
    if not isinstance(adapter, FeatureFusionAdapter):
        raise TypeError(f"save_adapter saves a fa.FeatureFusionAdapter, got {type(adapter).__name__}")
    typed = sorted(set(training) & {*IDENTITY_FIELDS, "modules_to_save"})
    if typed:
        raise TypeError(
            f"save_adapter records no {typed}: they are settings of a fused model, which FusedModel.save(dir) records "
            "(fa.attach(net, adapter, side, ...).save(dir))"
        )
    weights = _adapter_weights(adapter)
    description = _description(adapter, weights, tracker, _branches(side), training=training)
    return _write(Path(directory), weights, description, None)


def save_fused(fused: FusedModel, directory: str | os.PathLike, **training: Any) -> Path:
    """What :meth:`FusedModel.save` writes: the adapter, the side branches' specs, the binding (or hook spec),
    the precision, the digest of the frozen parts and the weights of the modules trained end to end."""
    weights = _adapter_weights(fused.adapter)
    finetuned_file = _tuned_file(fused)
    description = _description(
        fused.adapter,
        weights,
        fused.tracker_name or fused.binding,
        list(fused.side),
        spec=fused.spec,
        precision=fused.precision.requested,
        frozen_sha256=combined_digest(frozen_part_checksums(fused.net, list(fused.side))),
        finetuned=None if finetuned_file is None else FinetunedWeights(fused.modules_to_save, _sha256(finetuned_file)),
        sensor=fused.sensor,
        training=training,
    )
    return _write(Path(directory), weights, description, finetuned_file)


# ------------------------------------------------------------------------------------- reading
def _damaged(path: Path, what: str) -> AdapterFileError:
    return AdapterFileError(
        f"{path} is damaged ({what}); copy the adapter folder again, or save the adapter again with "
        "FusedModel.save / fa.save_adapter"
    )


_JSON_NAMES = {dict: "an object", list: "a list", str: "a string"}


def _expect(value: Any, kind: type, path: Path, key: str, optional: bool = True) -> Any:
    """``value`` when it is a JSON ``kind`` (or null where ``optional``), else the error naming the key."""
    if value is None and optional:
        return None
    if not isinstance(value, kind):
        raise _damaged(path, f"{key} must be {_JSON_NAMES[kind]}{' or null' if optional else ''}, found {value!r}")
    return value


def read_description(directory: str | os.PathLike) -> dict[str, Any]:
    """adapter.json of ``directory`` as format 2 data (a format 1 file converted), every field type-checked."""
    directory = Path(directory)
    path = directory / CONFIG_FILE
    if not path.is_file():
        raise MissingFileError(f"{path} does not exist; an adapter directory holds {CONFIG_FILE} and {WEIGHTS_FILE}")
    try:
        description = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise _damaged(path, f"not valid JSON: {exc}") from None
    if not isinstance(description, dict):
        raise _damaged(path, f"a JSON {type(description).__name__} where an object is expected")
    if description.get("format") != FORMAT_NAME:
        raise AdapterFileError(f"{path} is not a fusion-adapter description (format={description.get('format')!r})")
    version = description.get("format_version")  # every release wrote it: a description without it is damaged
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise _damaged(path, f"format_version must be a whole number >= 1, found {version!r}")
    if version > FORMAT_VERSION:
        raise AdapterFileError(
            f"{path} was written by fusion-adapter {description.get('library_version')} in format version "
            f"{version}; this fusion-adapter ({__version__}) reads up to {FORMAT_VERSION}: upgrade fusion-adapter"
        )
    if version == 1:
        description = _from_format_1(description)
    _expect(description.get("adapter"), dict, path, "adapter", optional=False)
    tracker = _expect(description.get("tracker"), dict, path, "tracker")
    if tracker is not None:
        _expect(tracker.get("name"), str, path, "tracker.name")
        _expect(tracker.get("hook_spec"), dict, path, "tracker.hook_spec")
    sides = _expect(description.get("side"), list, path, "side") or []
    for i, record in enumerate(sides):
        _expect(record, dict, path, f"side[{i}]", optional=False)
    for key in ("precision", "frozen_sha256", "weights_sha256", "adapter_sha256"):
        _expect(description.get(key), str, path, key)
    _expect(description.get("sensor"), dict, path, "sensor")
    finetuned = _expect(description.get("finetuned"), dict, path, "finetuned")
    if finetuned is not None:
        _expect(finetuned.get("modules"), list, path, "finetuned.modules", optional=False)
    _expect(description.get("training"), dict, path, "training")
    description["format_version"] = version
    return description


def _from_format_1(description: dict[str, Any]) -> dict[str, Any]:
    """A format 1 description in format 2's fields: the trainer's typed settings came as free-form ``extra``."""
    extra = description.get("extra") if isinstance(description.get("extra"), dict) else {}
    recipe = extra.get("recipe") if isinstance(extra.get("recipe"), dict) else {}
    steps = recipe.get("steps") if isinstance(recipe.get("steps"), list) else []
    finetuned = sorted({p for step in steps if isinstance(step, dict) for p in step.get("finetune", [])})
    side = description.get("side")
    return {
        **{k: v for k, v in description.items() if k != "extra"},
        "side": [side] if isinstance(side, dict) else side,
        "precision": recipe.get("precision"),
        "frozen_sha256": extra.get("frozen_sha256"),
        "finetuned": {"modules": finetuned, "file": FINETUNED_FILE, "sha256": None} if finetuned else None,
        "training": {k: v for k, v in extra.items() if k != "frozen_sha256"},
    }


def _info(description: dict[str, Any], directory: Path) -> AdapterInfo:
    path = directory / CONFIG_FILE
    try:
        config = AdapterConfig.from_dict(description["adapter"])
        tracker = description.get("tracker") or {}
        hook_spec = HookSpec.from_dict(tracker["hook_spec"]) if tracker.get("hook_spec") else None
    except (TypeError, ValueError, KeyError) as exc:
        raise _damaged(path, f"its adapter or hook settings do not describe one ({exc})") from None
    finetuned = description.get("finetuned")
    return AdapterInfo(
        config=config,
        library_version=str(description.get("library_version", "unknown")),
        tracker=tracker.get("name"),
        hook_spec=hook_spec,
        feature_dim=tracker.get("feature_dim"),
        sides=list(description.get("side") or []),
        precision=description.get("precision"),
        frozen_sha256=description.get("frozen_sha256"),
        finetuned=None if not finetuned else FinetunedWeights(tuple(finetuned["modules"]), finetuned.get("sha256")),
        sensor=description.get("sensor"),
        weights_sha256=description.get("weights_sha256"),
        adapter_sha256=description.get("adapter_sha256") or identity_of(description),
        training=dict(description.get("training") or {}),
        format_version=description["format_version"],
        path=directory,
    )


def read_adapter_info(directory: str | os.PathLike) -> AdapterInfo:
    """What an adapter folder's adapter.json says, checked (its identity included) but without the weights."""
    directory = Path(directory)
    description = read_description(directory)
    info = _info(description, directory)
    if not info.weights_sha256:
        raise AdapterFileError(
            f"{directory / CONFIG_FILE} records no weights_sha256, so {WEIGHTS_FILE} cannot be checked for "
            "truncation or corruption; save the adapter again with fa.save_adapter, or load it unchecked with "
            "fa.load_adapter(..., verify=False) if you trust the files"
        )
    if description["format_version"] >= 2 and description.get("adapter_sha256") != identity_of(description):
        raise AdapterFileError(
            f"{directory / CONFIG_FILE} was edited after it was saved: its settings no longer match its recorded "
            "identity (adapter_sha256), so the adapter would compute something it was not trained to. Restore the "
            "file from the run or save the adapter again (or load it unchecked with verify=False if you trust it)"
        )
    return info


def load_adapter(
    directory: str | os.PathLike,
    *,
    tracker: str | None = None,
    map_location: str | torch.device = "cpu",
    verify: bool = True,
) -> tuple[FeatureFusionAdapter, AdapterInfo]:
    """Rebuild an adapter from ``directory`` and load its weights strictly.

    Refuses a missing, truncated or corrupted weight file, a description without the weights' checksum
    or whose settings were edited (unless ``verify=False``, which skips both checks), weights holding
    NaN/Inf, a description from a newer format, weights that do not match the recorded architecture, and
    (when ``tracker`` is given) an adapter made for another tracker. The returned adapter carries
    ``checkpoint_info`` so that ``fa.attach`` can check it.
    """
    directory = Path(directory)
    info = read_adapter_info(directory) if verify else _info(read_description(directory), directory)
    if info.format_version < 2 and verify:
        warnings.warn(
            f"{directory} is an adapter folder of format {info.format_version} (fusion-adapter "
            f"{info.library_version}): its weights are checked, but its settings carry no checksum, so an edit to "
            f"{CONFIG_FILE} cannot be detected; save it again (fa.load_fused(...).save(dir)) to record one",
            FormatWarning,
            stacklevel=3,
        )
    weights_path = directory / WEIGHTS_FILE
    if not weights_path.is_file():
        raise MissingFileError(f"{weights_path} does not exist; an adapter directory holds {CONFIG_FILE} and {WEIGHTS_FILE}")
    weights = weights_path.read_bytes()
    if verify:
        if _sha256(weights) != info.weights_sha256:
            raise AdapterFileError(
                f"{weights_path} does not match the checksum recorded in {CONFIG_FILE}: the file is truncated or "
                "corrupted, or the two files come from different saves; copy (or save) the adapter again"
            )
    state = _read_tensors(weights, weights_path)
    adapter = FeatureFusionAdapter.from_config(info.config)
    missing, unexpected = _compare_keys(adapter.state_dict(), state)
    if missing or unexpected:
        raise AdapterFileError(
            f"{weights_path} does not fit the adapter described in {CONFIG_FILE}: "
            f"missing {missing or 'none'}, unexpected {unexpected or 'none'}"
        )
    adapter.load_state_dict(state, strict=True)
    adapter.to(map_location)
    if tracker is not None and info.tracker is not None and info.tracker != tracker:
        raise FusionAdapterError(f"{directory} holds an adapter for tracker {info.tracker!r}, not {tracker!r}")
    adapter.checkpoint_info = info
    return adapter, info


def _read_tensors(data: bytes, path: Path) -> dict[str, torch.Tensor]:
    try:
        state = load_safetensors_bytes(data)
    except (SafetensorError, ValueError) as exc:
        raise AdapterFileError(f"{path} is not a readable safetensors file ({exc}); copy it again") from None
    broken = sorted(k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all()))
    if broken:
        raise AdapterFileError(
            f"{path} holds NaN/Inf values in {', '.join(broken[:5])}{' ...' if len(broken) > 5 else ''}: "
            "an adapter trained into non-finite weights (or a damaged file) would fuse garbage; use an earlier "
            "checkpoint, or train again with a lower learning rate"
        )
    return state


def read_finetuned(info: AdapterInfo, verify: bool = True) -> dict[str, torch.Tensor]:
    """The weights of the modules an adapter's run trained end to end (empty when it trained none)."""
    if info.finetuned is None or info.path is None:
        return {}
    path = info.path / FINETUNED_FILE
    if not path.is_file():
        raise MissingFileError(
            f"{path} does not exist, but {CONFIG_FILE} says the run trained {list(info.finetuned.modules)} end to end; "
            "copy the whole adapter folder (finetuned.safetensors included)"
        )
    data = path.read_bytes()
    if verify and info.finetuned.sha256 is not None and _sha256(data) != info.finetuned.sha256:
        raise AdapterFileError(
            f"{path} does not match the checksum recorded in {CONFIG_FILE}: it is truncated or corrupted, or comes "
            "from another save; copy the adapter folder again"
        )
    return _read_tensors(data, path)


def load_fused(
    directory: str | os.PathLike,
    *,
    net: torch.nn.Module | None = None,
    side: torch.nn.Module | list[torch.nn.Module] | None = None,
    verify: bool = True,
    precision: str | None = None,
    autocast_tracker: bool = False,
    **network_kwargs: Any,
) -> FusedModel:
    """Rebuild the fused tracker an adapter folder describes: network, side branches, adapter, fine-tuned
    modules, hooks; the one loader of saved adapters (the integrations, track, eval, export and the demo use it).

    The network comes from the recorded tracker binding (``network_kwargs``, e.g. ``checkpoint=`` or
    ``pretrained=True``, go to its builder) unless ``net`` is given; the side branches are recreated from
    their recorded registry names and settings unless ``side`` is given. The weights of modules an end-to-end
    step trained (``finetuned.safetensors``) go into the fused model's ``modules_to_save``, so ``disabled()``
    and ``detach()`` still give the untouched tracker. ``precision`` (default: the one the adapter was trained
    in, else fp32) and ``autocast_tracker`` go to :func:`fa.attach <fusion_adapter.attach.attach>`. With
    ``verify`` the frozen network and side branches must be the very ones the adapter was trained with (the
    digest its training recorded), so that a forgotten ``pretrained=True`` or a wrong checkpoint never fuses
    silently; ``verify=False`` skips that and the checksums of the files.
    """
    from .attach import attach
    from .precision import check_precision
    from .registry import TRACKERS

    if precision is not None:
        check_precision(precision)  # before anything is loaded
    adapter, info = load_adapter(directory, verify=verify)
    tuned = read_finetuned(info, verify=verify)
    given_net = net
    if net is None:
        if info.tracker is None:
            raise FusionAdapterError(f"{directory} records no tracker binding; pass net= (and attach with its HookSpec)")
        net = TRACKERS.create(info.tracker, **network_kwargs)
    if side is None:
        if not info.sides:
            raise FusionAdapterError(
                f"{directory} records no side branch; pass side= (the module the adapter was trained with)"
            )
        side = [rebuild_side(record, directory) for record in info.sides]
    if verify:
        net = verified_frozen_parts(info, net, side, directory, given_net is not None, network_kwargs)
    options = {
        "precision": precision or info.precision or "fp32",
        "autocast_tracker": autocast_tracker,
        "modules_to_save": info.finetuned.modules if info.finetuned is not None else (),
    }
    if info.tracker is not None:
        fused = attach(net, adapter, side, tracker=info.tracker, **options)
    elif info.hook_spec is not None:
        fused = attach(net, adapter, side, spec=info.hook_spec, **options)
    else:
        raise FusionAdapterError(f"{directory} records neither a tracker nor a hook spec; attach it yourself with fa.attach")
    if tuned:
        fused.load_tuned_parameters(tuned, f"{Path(directory) / FINETUNED_FILE}")
    if info.sensor is not None:
        fused.sensor = info.sensor  # what it was trained on, preparation included, not only what the branches say
    return fused


def _frozen_digest(info: AdapterInfo, net: nn.Module, side: nn.Module | list[nn.Module]) -> str:
    """The digest of the frozen parts as the adapter's format records it."""
    # Format 1 left the fine-tuned modules out of the digest (they were trained in place); format 2 keeps the
    # originals untouched beside the trained copies and digests all of them.
    left_out = info.finetuned.modules if info.finetuned is not None and info.format_version < 2 else ()
    return combined_digest(frozen_part_checksums(net, side, left_out))


def _earlier_release(
    info: AdapterInfo, side: list[nn.Module], directory: str | os.PathLike, network_kwargs: dict[str, Any]
) -> nn.Module | None:
    """The network of the earlier bundled release whose digest the adapter recorded (None when none is): a bundled
    network replaced by a better release never strands the adapters trained on the old one."""
    from .registry import TRACKERS
    from .weights import earlier_releases

    for release in earlier_releases():
        try:
            candidate = TRACKERS.create(info.tracker, **{**network_kwargs, "pretrained": release})
        except MissingFileError:
            continue  # this network has no release of that name
        if _frozen_digest(info, candidate, side) == info.frozen_sha256:
            warnings.warn(
                f"{directory} was trained on release {release!r} of the bundled {info.tracker} weights, not on the "
                f"current ones; it fuses with that release (pass pretrained={release!r} to ask for it)",
                EarlierWeightsWarning,
                stacklevel=4,
            )
            return candidate
    return None


def verified_frozen_parts(
    info: AdapterInfo,
    net: nn.Module,
    side: list[nn.Module],
    directory: str | os.PathLike,
    net_given: bool,
    network_kwargs: dict[str, Any],
) -> nn.Module:
    """``net`` when its frozen weights and the side branches' are those the adapter was trained on; for a network
    built with ``pretrained=True``, the earlier bundled release they are; otherwise an error naming the fix."""
    if not info.frozen_sha256:
        return net  # adapters saved outside a fused model (fa.save_adapter) record no digest
    found = _frozen_digest(info, net, side)
    if found == info.frozen_sha256:
        return net
    if not net_given and network_kwargs.get("pretrained") is True:
        earlier = _earlier_release(info, side, directory, network_kwargs)
        if earlier is not None:
            return earlier
    source = "the net= you passed" if net_given else f"the {info.tracker} network built from the arguments given"
    raise FusionAdapterError(
        f"{directory}: the frozen tracker and side branch weights (digest {found[:12]}) are not the ones this "
        f"adapter was trained with (digest {info.frozen_sha256[:12]}); {source} differs. Build the network the "
        "run used (pretrained=True for the bundled tiny trackers, pretrained='TAG' for an earlier release of "
        "them, or checkpoint=PATH), pass net=/side= with those weights, or verify=False to fuse anyway"
    )


def rebuild_side(record: dict[str, Any], directory: str | os.PathLike) -> nn.Module:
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
