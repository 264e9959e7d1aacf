"""HookSpec: where a tracker's images enter and where the features to fuse leave, by module path."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class HookSpec:
    """Dotted module paths of the two hook points of a tracker network.

    ``image_module``: a forward pre-hook reads its first positional argument, the images (B,3,H,W).
    ``feature_module``: a forward hook replaces its output by the fused features; ``feature_key``
    selects the entry when that output is a dict (a key) or a tuple/list (an index).
    """

    image_module: str
    feature_module: str
    feature_key: str | int | None = None

    def __post_init__(self) -> None:
        for name in ("image_module", "feature_module"):
            value = getattr(self, name)
            if not isinstance(value, str):
                raise TypeError(f"HookSpec.{name} must be a dotted module path (str), got {value!r}")
        if self.feature_key is not None and not isinstance(self.feature_key, (str, int)):
            raise TypeError(f"HookSpec.feature_key must be a str, an int or None, got {self.feature_key!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> HookSpec:
        return cls(data["image_module"], data["feature_module"], data.get("feature_key"))
