"""Weights that ship inside the package (safetensors, made by the project's own commands).

docs/results.md gives the command, seed and time that produced each file.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import MissingFileError

WEIGHTS_DIR = Path(__file__).resolve().parent


def bundled_weights(name: str) -> Path:
    """The bundled safetensors file of ``name`` (e.g. 'tomp_tiny'); a clear error when it is not shipped."""
    path = WEIGHTS_DIR / f"{name}.safetensors"
    if not path.is_file():
        shipped = sorted(p.stem for p in WEIGHTS_DIR.glob("*.safetensors"))
        raise MissingFileError(
            f"no bundled weights for {name!r} (expected {path}); bundled: {', '.join(shipped) or 'none'}. "
            "Use pretrained=False, or pass checkpoint=PATH to weights you trained"
        )
    return path
