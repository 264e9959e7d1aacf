"""Named render presets: frame size, sequences per class, sequence length."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from .scene import OPAQUE_CLASSES, TRANSPARENT_CLASSES


@dataclass(frozen=True)
class SynthPreset:
    """What a synthetic benchmark contains; the seed decides everything else."""

    name: str
    width: int
    height: int
    sequences_per_class: int
    opaque_sequences_per_class: int
    min_frames: int
    max_frames: int
    transparent_classes: tuple[str, ...] = TRANSPARENT_CLASSES
    opaque_classes: tuple[str, ...] = OPAQUE_CLASSES
    jpeg_quality: int = 90

    def __post_init__(self) -> None:
        if self.width < 32 or self.height < 32:
            raise ValueError(f"preset {self.name!r}: frames must be at least 32x32, got {self.width}x{self.height}")
        if not 1 <= self.min_frames <= self.max_frames:
            raise ValueError(f"preset {self.name!r}: need 1 <= min_frames <= max_frames, got "
                             f"{self.min_frames}..{self.max_frames}")
        unknown = set(self.transparent_classes) - set(TRANSPARENT_CLASSES) | (
            set(self.opaque_classes) - set(OPAQUE_CLASSES))
        if unknown:
            raise ValueError(f"preset {self.name!r}: unknown classes {sorted(unknown)}; known: "
                             f"{', '.join(TRANSPARENT_CLASSES + OPAQUE_CLASSES)}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready fields, for the manifest."""
        out = asdict(self)
        out["transparent_classes"] = list(self.transparent_classes)
        out["opaque_classes"] = list(self.opaque_classes)
        return out


PRESETS: dict[str, SynthPreset] = {
    "tiny": SynthPreset("tiny", 96, 72, 1, 1, 6, 8, opaque_classes=("OpaqueBall", "OpaqueBox")),
    "totb-mini": SynthPreset("totb-mini", 192, 144, 3, 3, 40, 56),
}


def get_preset(preset: str | SynthPreset) -> SynthPreset:
    """Look a preset up by name (or pass a SynthPreset through)."""
    if isinstance(preset, SynthPreset):
        return preset
    try:
        return PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown synthetic preset {preset!r}; known presets: {', '.join(PRESETS)} "
                         "(or pass a SynthPreset object)") from None
