"""``thermal_tiny``: a small ResNet on the infrared channel of RGB-T frames (``side_input="aux"``, one channel).

The network is ``depth_tiny``'s (:class:`~.depth.DepthResNetBranch`, width 16, one basic block per stage, 64
channels at stride 16) on the grey infrared channel as the RGB-T readers prepare it (``ThermalPreprocessing()``:
8-bit as stored, 16-bit stretched per frame; uint8 / 255 in [0, 1]); only the sensor differs, and the branch says
so in ``aux_modality``. The bundled weights were trained by ``fusion-adapter train-side --branch thermal_tiny`` to
segment the warm target from infrared alone on the synthetic RGB-T benchmark (``rgbt-mini``, seed 1).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import FusionAdapterError
from ..registry import register_side_branch
from ..weights import bundled_weights
from .depth import TINY, DepthResNetBranch, _build


class ThermalResNetBranch(DepthResNetBranch):
    """A ResNet on the infrared aux channel(s): the depth ResNet's network and weight format, for the thermal sensor."""

    aux_modality = "thermal"


@register_side_branch("thermal_tiny")
def thermal_tiny(
    checkpoint: str | Path | None = None, *, pretrained: bool = False, strict: bool = True, **kwargs: Any
) -> ThermalResNetBranch:
    """A small ResNet (width 16, one basic block per stage; 64 ch at stride 16) on one grey infrared channel;
    ``pretrained=True`` loads the bundled weights, trained to segment the warm target on the synthetic RGB-T data."""
    if pretrained:
        if checkpoint is not None:
            raise FusionAdapterError("pass either pretrained=True or checkpoint=..., not both")
        checkpoint = bundled_weights("thermal_tiny")
    return _build(TINY, checkpoint, strict, ThermalResNetBranch, aux_channels=1, **kwargs)
