"""Weight files of side branches: reading state dicts, load reports and writing branch weights.

Shared by every branch that loads a user's checkpoint or ships its own weights (Trans2Seg, the depth
ResNets): one reader of safetensors / weights-only torch files, one load report, one writer.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, Self

import torch
from torch import nn

from ..errors import FusionAdapterError, MissingFileError
from ..fileio import atomic_write_bytes

logger = logging.getLogger(__name__)


class ConfigRecord:
    """Mixin of a branch's frozen-dataclass config: a JSON-ready dict for weight files, and back (tuples are
    stored as lists; keys this version does not know are ignored, so newer files still load)."""

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (stored in the metadata of saved weights)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        """Build from a dict, ignoring keys this version does not know (forward compatible)."""
        known = {f.name for f in fields(cls)}
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k in known})


@dataclass
class BranchLoadReport:
    """What a checkpoint load did: keys loaded, ignored on purpose (by reason), missing, unexpected, mis-shaped.

    ``notes`` are conversions made on the way (e.g. an averaged conv1); subclasses name their reasons for
    ignoring keys in ``REASONS`` (reason -> how the report says it).
    """

    REASONS: ClassVar[dict[str, str]] = {}

    loaded: list[str] = field(default_factory=list)
    ignored: dict[str, list[str]] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when every model key was loaded and nothing unknown or mis-shaped was found."""
        return not (self.missing or self.unexpected or self.mismatched)

    def __str__(self) -> str:
        lines = [f"loaded {len(self.loaded)} tensors", *self.notes]
        for reason, keys in sorted(self.ignored.items()):
            if keys:
                lines.append(f"ignored {len(keys)} {self.REASONS.get(reason, f'{reason} keys on purpose')}")
        if self.missing:
            lines.append(f"missing {len(self.missing)} keys the model needs: {preview(self.missing)}")
        if self.unexpected:
            lines.append(f"unexpected {len(self.unexpected)} keys: {preview(self.unexpected)}")
        if self.mismatched:
            shown = ", ".join(f"{k}: checkpoint {a} vs model {b}" for k, (a, b) in list(self.mismatched.items())[:3])
            lines.append(f"shape mismatch in {len(self.mismatched)} keys ({shown})")
        return "; ".join(lines)


def map_checkpoint(
    state: Mapping[str, torch.Tensor],
    own: Mapping[str, torch.Tensor],
    map_key: Callable[[str], tuple[str | None, str | None]],
    report: BranchLoadReport,
) -> dict[str, torch.Tensor]:
    """The checkpoint's tensors under the branch's key names; ``map_key`` gives (our key, None) or (None, why
    it is ignored), and ``report`` records the ignored and the unexpected keys."""
    mapped: dict[str, torch.Tensor] = {}
    for key, tensor in state.items():
        target, reason = map_key(key)
        if target is None:
            report.ignored.setdefault(reason or "other", []).append(key)
        elif target not in own:
            report.unexpected.append(key)
        else:
            mapped[target] = tensor
    return mapped


def install_weights(branch: nn.Module, mapped: Mapping[str, torch.Tensor], report: BranchLoadReport, name: str) -> None:
    """Load the checked tensors (all but the mis-shaped ones) into ``branch``, keep it frozen if it was, and keep
    ``report`` as ``branch.load_report``."""
    branch.load_state_dict({k: v for k, v in mapped.items() if k not in report.mismatched}, strict=False)
    if getattr(branch, "frozen", False):
        branch.freeze()
    branch.load_report = report
    logger.info("%s side branch: %s", name, report)


def preview(keys: Sequence[str], limit: int = 6) -> str:
    """The first ``limit`` keys, and how many more there are."""
    shown = ", ".join(keys[:limit])
    return shown + (f", ... (+{len(keys) - limit} more)" if len(keys) > limit else "")


def read_state_dict(source: str | Path | Mapping[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Tensors and metadata from a safetensors file, a weights-only torch file or a mapping."""
    if isinstance(source, Mapping):
        state, metadata = dict(source), {}
    else:
        path = Path(source)
        if not path.is_file():
            raise MissingFileError(f"checkpoint {str(path)!r} does not exist")
        if path.suffix == ".safetensors":
            from safetensors import safe_open

            with safe_open(str(path), framework="pt") as handle:
                metadata = dict(handle.metadata() or {})
                state = {key: handle.get_tensor(key) for key in handle.keys()}
        else:
            try:
                state = torch.load(str(path), map_location="cpu", weights_only=True)
            except Exception as exc:
                raise FusionAdapterError(
                    f"{str(path)!r} is not a weights-only torch checkpoint ({exc}); save the state dict alone "
                    "(torch.save(model.state_dict(), path)) or convert it to .safetensors"
                ) from exc
            metadata = {}
            if not isinstance(state, Mapping):
                raise FusionAdapterError(f"{str(path)!r} holds a {type(state).__name__}, not a state dict of tensors")
    for wrapper in ("state_dict", "model", "net"):
        if isinstance(state.get(wrapper), Mapping):
            state = dict(state[wrapper])
            break
    state = {k: v for k, v in state.items() if isinstance(v, torch.Tensor)}
    if not state:
        raise FusionAdapterError("the checkpoint holds no tensors; expected the state dict of a side branch")
    return state, metadata


def library_metadata(path: str | Path, weights_format: str, instead: str) -> dict[str, str]:
    """The metadata of a weights file this library wrote in ``weights_format``; ``instead`` says what to do with
    a file it did not write (e.g. create the branch from it as a plain checkpoint)."""
    _, metadata = read_state_dict(path)
    if metadata.get("format") != weights_format:
        raise FusionAdapterError(
            f"{str(path)!r} was not written by fusion-adapter (no '{weights_format}' metadata); {instead}"
        )
    return metadata


def save_branch_weights(
    branch: nn.Module,
    path: str | Path,
    metadata: Mapping[str, Any],
    extra: Mapping[str, torch.Tensor] | None = None,
) -> Path:
    """Write ``branch``'s weights (plus ``extra`` tensors, e.g. a ``seg_head.*`` head) as safetensors, atomically;
    ``metadata`` values that are not strings are stored as JSON."""
    from safetensors.torch import save

    tensors = {k: v.detach().contiguous().cpu() for k, v in branch.state_dict().items()}
    tensors.update({k: v.detach().contiguous().cpu() for k, v in (extra or {}).items()})
    meta = {k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()}
    path = Path(path)
    atomic_write_bytes(path, save(tensors, metadata=meta))
    return path
