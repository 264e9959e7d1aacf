"""Synthetic TOTB-style benchmark: transparent and opaque objects rendered over procedural scenes.

    from fusion_adapter.data.synthetic import render_benchmark, contact_sheet
    render_benchmark("synth", preset="totb-mini", seed=0)
    contact_sheet("synth", "sheet.png")
    render_benchmark("rgbd", preset="rgbd-camo-mini", seed=0)   # RGB-D, half camouflaged, DepthTrack layout
    render_benchmark("rgbt", preset="rgbt-mini", seed=0)        # RGB-T, low-light and camouflaged, LasHeR layout
"""

from __future__ import annotations

from .benchmark import (
    SequenceKey,
    planned_sequences,
    render_benchmark,
    render_key,
    sequence_names,
    write_depthtrack_sequence,
    write_lasher_sequence,
    write_sequence,
)
from .contact import contact_sheet
from .presets import PRESETS, SynthPreset, get_preset
from .scene import ATTRIBUTES, OPAQUE_CLASSES, THRESHOLDS, TRANSPARENT_CLASSES, RenderedSequence, render_sequence

__all__ = [
    "ATTRIBUTES",
    "OPAQUE_CLASSES",
    "PRESETS",
    "THRESHOLDS",
    "TRANSPARENT_CLASSES",
    "RenderedSequence",
    "SequenceKey",
    "SynthPreset",
    "contact_sheet",
    "get_preset",
    "planned_sequences",
    "render_benchmark",
    "render_key",
    "render_sequence",
    "sequence_names",
    "write_depthtrack_sequence",
    "write_lasher_sequence",
    "write_sequence",
]
