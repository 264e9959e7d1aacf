"""Weights that ship inside the package (safetensors, made by the project's own commands).

docs/results.md gives the command, seed and time that produced each file. ``NAME.safetensors`` is the current
release of a network's weights; an earlier release that adapters may have been trained on stays beside it as
``NAME.TAG.safetensors`` (``pretrained="TAG"``), so that replacing a bundled network never strands an adapter.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import MissingFileError

WEIGHTS_DIR = Path(__file__).resolve().parent


def bundled_weights(name: str, release: str | None = None) -> Path:
    """The bundled safetensors file of ``name`` (e.g. 'tomp_tiny'), or of its earlier ``release`` (e.g. 'r1');
    a clear error when it is not shipped."""
    stem = name if release is None else f"{name}.{release}"
    path = WEIGHTS_DIR / f"{stem}.safetensors"
    if not path.is_file():
        shipped = sorted(p.stem for p in WEIGHTS_DIR.glob("*.safetensors"))
        raise MissingFileError(
            f"no bundled weights for {stem!r} (expected {path}); bundled: {', '.join(shipped) or 'none'}. "
            "Use pretrained=False, or pass checkpoint=PATH to weights you trained"
        )
    return path


def earlier_releases() -> list[str]:
    """The release tags of every earlier release shipped (``NAME.TAG.safetensors``), sorted."""
    return sorted({p.stem.split(".", 1)[1] for p in WEIGHTS_DIR.glob("*.*.safetensors")})
