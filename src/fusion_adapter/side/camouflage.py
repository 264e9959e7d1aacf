"""``camouflage_tiny``: the trans2seg_tiny network trained to segment camouflaged targets (RGB side branch).

Same architecture as ``trans2seg_tiny`` (:class:`~.trans2seg.Trans2SegBranch` with the tiny config); only
the data differ: the bundled weights were trained by ``fusion-adapter train-side --branch camouflage_tiny``
on the synthetic RGB-D benchmark's camouflaged sequences (targets wearing the background's texture), to
show that a side branch is swapped by name.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..errors import FusionAdapterError
from ..registry import register_side_branch
from ..weights import bundled_weights
from .trans2seg import TINY, Trans2SegBranch, _build


@register_side_branch("camouflage_tiny")
def camouflage_tiny(
    checkpoint: str | Path | None = None,
    *,
    pretrained: bool = False,
    strict: bool = True,
    config: Mapping[str, Any] | None = None,
    **kwargs: Any,
) -> Trans2SegBranch:
    """trans2seg_tiny's network (128 ch at stride 16, RGB); ``pretrained=True`` loads the bundled weights,
    trained on the synthetic camouflage masks (see docs/side_branches.md)."""
    if pretrained:
        if checkpoint is not None:
            raise FusionAdapterError("pass either pretrained=True or checkpoint=..., not both")
        checkpoint = bundled_weights("camouflage_tiny")
    return _build(TINY, checkpoint, strict, config, **kwargs)
