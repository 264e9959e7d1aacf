"""Qualitative strips: frames of a few sequences with the ground truth and each tracker's box drawn.

Like the paper's figure 1: a reader sees at a glance where one tracker holds the transparent target
and another drifts to the background.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from ..data.sequence import TrackingSequence
from ..errors import FusionAdapterError
from ..fileio import atomic_write_bytes
from .runner import read_results, results_path

GROUND_TRUTH_COLOUR = (80, 220, 80)
TRACKER_COLOURS = ((230, 60, 60), (60, 140, 255), (240, 200, 40), (200, 80, 220))


def _draw_box(image: np.ndarray, box: np.ndarray, colour: tuple[int, int, int], thickness: int) -> None:
    if not np.all(np.isfinite(box)) or box[2] <= 0 or box[3] <= 0:
        return
    x, y, w, h = (int(round(v)) for v in box)
    cv2.rectangle(image, (x, y), (x + w - 1, y + h - 1), colour, thickness, cv2.LINE_AA)


def qualitative_strip(
    sequences: Sequence[TrackingSequence],
    results: Mapping[str, str | Path],
    out_path: str | Path,
    *,
    frames_per_sequence: int = 4,
    scale: float = 2.0,
) -> Path:
    """Write a PNG grid (a row per sequence, frames evenly spread) with gt in green and each result set's box.

    The legend row names the colours; frames are RGB uint8 as the datasets decode them.
    """
    if not sequences or not results:
        raise FusionAdapterError("qualitative_strip needs at least one sequence and one result set")
    if len(results) > len(TRACKER_COLOURS):
        raise FusionAdapterError(
            f"qualitative_strip draws at most {len(TRACKER_COLOURS)} result sets, got {len(results)}"
        )
    boxes = {
        name: {s.name: read_results(results_path(folder, s.name)) for s in sequences}
        for name, folder in results.items()
    }
    rows = []
    for sequence in sequences:
        indices = np.linspace(0, len(sequence) - 1, frames_per_sequence).round().astype(int)
        tiles = []
        for index in indices:
            rgb = sequence.frame(int(index))[:, :, :3]  # stacked RGB-D / RGB-T frames: the RGB part
            frame = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
            _draw_box(frame, sequence.gt_boxes[index] * scale, GROUND_TRUTH_COLOUR, 2)
            for per_sequence, colour in zip(boxes.values(), TRACKER_COLOURS):
                predicted = per_sequence[sequence.name]
                if index < len(predicted):
                    _draw_box(frame, predicted[index] * scale, colour, 2)
            label = f"{sequence.name} #{index + 1}"
            cv2.putText(frame, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(frame)
        rows.append(np.concatenate(tiles, axis=1))
    width = max(row.shape[1] for row in rows)
    legend = np.full((28, width, 3), 24, dtype=np.uint8)
    x = 8
    for label, colour in [("ground truth", GROUND_TRUTH_COLOUR), *zip(results, TRACKER_COLOURS)]:
        cv2.rectangle(legend, (x, 8), (x + 14, 20), colour, -1)
        cv2.putText(legend, label, (x + 20, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (235, 235, 235), 1, cv2.LINE_AA)
        x += 30 + 9 * len(label)
    padded = [np.pad(row, ((0, 0), (0, width - row.shape[1]), (0, 0))) for row in rows]
    grid = np.concatenate([legend, *padded], axis=0)
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"OpenCV could not encode the qualitative strip for {out_path}")
    atomic_write_bytes(out_path, encoded.tobytes())
    return Path(out_path)
