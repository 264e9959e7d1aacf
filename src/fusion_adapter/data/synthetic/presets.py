"""Named render presets: frame size, sequences per class, sequence length, and what else to render."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from ...errors import FusionAdapterError
from .scene import OPAQUE_CLASSES, TRANSPARENT_CLASSES

LAYOUTS = ("totb", "depthtrack", "lasher")
MASKS = ("transparent", "target")
#: Fields added after the first presets, with their defaults: left out of the manifest while at the default.
LATER_FIELDS: dict[str, Any] = {"depth": False, "camouflaged_per_class": 0, "layout": "totb", "mask": "transparent",
                                "thermal": False, "low_light_per_class": 0}
#: The RGB-T presets' classes: the opaque set and eight transparent classes of distinct shapes.
RGBT_CLASSES = ("Beaker", "Bulb", "GlassBall", "GlassBottle", "GlassCup", "MagnifyingGlass", "WineGlass",
                "WubbleBubble")

#: The bundled tomp_tiny's training set (docs/results.md): opaque classes only, 40 sequences each.
TOMP_PRETRAIN = dict(width=192, height=144, sequences_per_class=0, opaque_sequences_per_class=40,
                     min_frames=40, max_frames=56, transparent_classes=(), opaque_classes=OPAQUE_CLASSES)


@dataclass(frozen=True)
class SynthPreset:
    """What a synthetic benchmark contains; the seed decides everything else.

    ``stream`` names the random stream that keys every sequence (default: ``name``): presets that share
    it render the same sequence for the same class, index, frame size and seed, so a smaller preset can
    hold exactly the first sequences of a larger one.

    ``depth`` adds a depth channel and ``thermal`` an infrared one; ``camouflaged_per_class`` adds that many
    camouflaged sequences per class (``Camo<Class>_<N>``) and ``low_light_per_class`` that many low-light ones
    (``LowLight<Class>_<N>``); ``layout`` is ``"totb"``, ``"depthtrack"`` (which needs depth) or ``"lasher"``
    (which needs thermal) and ``mask`` what the masks mark: ``"transparent"`` (TOTB's transparent body) or
    ``"target"`` (the whole visible target).
    """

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
    stream: str = ""
    depth: bool = False
    camouflaged_per_class: int = 0
    layout: str = "totb"
    mask: str = "transparent"
    thermal: bool = False
    low_light_per_class: int = 0

    def __post_init__(self) -> None:
        if not self.stream:
            object.__setattr__(self, "stream", self.name)
        if self.layout not in LAYOUTS:
            raise FusionAdapterError(f"preset {self.name!r}: layout must be one of {', '.join(LAYOUTS)}, "
                                     f"got {self.layout!r}")
        if self.layout == "depthtrack" and not self.depth:
            raise FusionAdapterError(f"preset {self.name!r}: the depthtrack layout stores depth frames; "
                                     "set depth=True (or use layout='totb')")
        if (self.layout == "lasher") != self.thermal or (self.thermal and self.depth):
            raise FusionAdapterError(f"preset {self.name!r}: infrared frames are written in the lasher layout, which "
                                     "stores colour and infrared frames only: set thermal=True, depth=False and "
                                     "layout='lasher' together")
        if self.mask not in MASKS:
            raise FusionAdapterError(f"preset {self.name!r}: mask must be one of {', '.join(MASKS)}, got {self.mask!r}")
        for count in ("camouflaged_per_class", "low_light_per_class"):
            if getattr(self, count) < 0:
                raise FusionAdapterError(f"preset {self.name!r}: {count} must be 0 or more, got "
                                         f"{getattr(self, count)}")
        if self.width < 32 or self.height < 32:
            raise FusionAdapterError(
                f"preset {self.name!r}: frames must be at least 32x32, got {self.width}x{self.height}"
            )
        if not 1 <= self.min_frames <= self.max_frames:
            raise FusionAdapterError(f"preset {self.name!r}: need 1 <= min_frames <= max_frames, got "
                             f"{self.min_frames}..{self.max_frames}")
        unknown = set(self.transparent_classes) - set(TRANSPARENT_CLASSES) | (
            set(self.opaque_classes) - set(OPAQUE_CLASSES))
        if unknown:
            raise FusionAdapterError(f"preset {self.name!r}: unknown classes {sorted(unknown)}; known: "
                             f"{', '.join(TRANSPARENT_CLASSES + OPAQUE_CLASSES)}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready fields, for the manifest; the later fields only when set, so older manifests still match."""
        out = asdict(self)
        out["transparent_classes"] = list(self.transparent_classes)
        out["opaque_classes"] = list(self.opaque_classes)
        for name, default in LATER_FIELDS.items():
            if out[name] == default:
                del out[name]
        return out

    @property
    def extended(self) -> bool:
        """Whether the preset renders more than TOTB's RGB sequences (depth, infrared, camouflage, low light or
        another layout)."""
        return any(getattr(self, name) != default for name, default in LATER_FIELDS.items())


PRESETS: dict[str, SynthPreset] = {
    "tiny": SynthPreset("tiny", 96, 72, 1, 1, 6, 8, opaque_classes=("OpaqueBall", "OpaqueBox")),
    "totb-mini": SynthPreset("totb-mini", 192, 144, 3, 6, 40, 56),
    "tomp-pretrain": SynthPreset("tomp-pretrain", **TOMP_PRETRAIN),
    # The first 10 sequences per class of tomp-pretrain: what the demo adapter trains on as TOTEM adds LaSOT.
    "tomp-pretrain-mini": SynthPreset(
        "tomp-pretrain-mini", **{**TOMP_PRETRAIN, "opaque_sequences_per_class": 10}, stream="tomp-pretrain"
    ),
    # RGB-D in DepthTrack's layout, 2 ordinary + 2 camouflaged sequences per class, whole-target masks:
    # the data of the depth and camouflage side branches and of the RGB-D demo.
    "rgbd-camo-mini": SynthPreset("rgbd-camo-mini", 160, 120, 2, 2, 30, 60, depth=True, camouflaged_per_class=2,
                                  layout="depthtrack", mask="target"),
    # rgbd-camo-mini cut to seconds (one glass and one opaque class), for the test of the RGB-D demo.
    "rgbd-camo-tiny": SynthPreset("rgbd-camo-tiny", 96, 72, 2, 2, 6, 8, transparent_classes=("GlassBall",),
                                  opaque_classes=("OpaqueBox",), depth=True, camouflaged_per_class=2,
                                  layout="depthtrack", mask="target"),
    # RGB-T in LasHeR's layout: per class 2 ordinary, 2 camouflaged and 2 low-light sequences, a warm target in the
    # 16-bit infrared: the data of the thermal side branch and of the RGB-T demo.
    "rgbt-mini": SynthPreset("rgbt-mini", 160, 120, 2, 2, 30, 60, transparent_classes=RGBT_CLASSES,
                             camouflaged_per_class=2, low_light_per_class=2, thermal=True, layout="lasher",
                             mask="target"),
    # rgbt-mini cut to seconds (one glass and one opaque class, one sequence per condition), for the tests.
    "rgbt-tiny": SynthPreset("rgbt-tiny", 96, 72, 1, 1, 6, 8, transparent_classes=("GlassBall",),
                             opaque_classes=("OpaqueBox",), camouflaged_per_class=1, low_light_per_class=1,
                             thermal=True, layout="lasher", mask="target"),
}


def get_preset(preset: str | SynthPreset) -> SynthPreset:
    """Look a preset up by name (or pass a SynthPreset through)."""
    if isinstance(preset, SynthPreset):
        return preset
    try:
        return PRESETS[preset]
    except KeyError:
        raise FusionAdapterError(f"unknown synthetic preset {preset!r}; known presets: {', '.join(PRESETS)} "
                         "(or pass a SynthPreset object)") from None
