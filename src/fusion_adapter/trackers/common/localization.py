"""Score-map localisation with pytracking's target-not-found / distractor / hard-negative logic (ATOM, DiMP, ToMP).

:func:`localize` reads one score map (H, W) at the resolution the tracker computed it (one value per cell) and
classifies the frame:

- ``not_found``: the highest score is below ``target_not_found_threshold``;
- otherwise the target neighbourhood (``target_neighborhood_scale`` times the target size, in cells, around the
  peak) is masked out and the second peak examined. If it exceeds ``distractor_threshold`` times the first, the
  distances of both peaks to the previous target position decide: exactly one of them within
  ``displacement_scale * sqrt(H * W) / 2`` cells gives ``hard_negative`` with that peak as the target; both near or
  both far give ``uncertain`` (first peak);
- a second peak above ``hard_negative_threshold`` times the first (and above the not-found threshold) gives
  ``hard_negative``; else ``normal``.

The caller maps the chosen cell back to the image (that mapping depends on the tracker's score grid). Trackers use
the flags to decide what to learn from the frame: nothing when not found or uncertain, a faster update on a hard
negative.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch

from ...errors import FusionAdapterError

__all__ = ["FLAGS", "Localization", "LocalizationParams", "localize", "peak"]

FLAGS = ("normal", "hard_negative", "uncertain", "not_found")


@dataclass(frozen=True)
class LocalizationParams:
    """Thresholds of :func:`localize` (pytracking's defaults for ATOM, DiMP and ToMP)."""

    target_not_found_threshold: float = 0.25
    distractor_threshold: float = 0.8
    hard_negative_threshold: float = 0.5
    target_neighborhood_scale: float = 2.2
    displacement_scale: float = 0.8

    @classmethod
    def of(cls, settings: object) -> LocalizationParams:
        """The thresholds a tracker's flat parameter object holds under these names (pytracking's)."""
        return cls(**{f.name: getattr(settings, f.name) for f in fields(cls)})


#: pytracking's thresholds, which the flat parameter classes of DiMP, ATOM and ToMP take as their defaults.
DEFAULT_LOCALIZATION = LocalizationParams()


@dataclass(frozen=True)
class Localization:
    """Outcome of :func:`localize`: the ``flag``, the chosen cell ``peak`` (row, col), the map's maximum
    ``max_score`` and, where computed, the second peak ``distractor`` (row, col) and its score."""

    flag: str
    peak: tuple[int, int]
    max_score: float
    distractor: tuple[int, int] | None = None
    distractor_score: float | None = None


def peak(scores: torch.Tensor) -> tuple[float, tuple[int, int]]:
    """Maximum of a score map (H, W) and its cell (row, col); the first one in row-major order on ties."""
    width = scores.shape[-1]
    return float(scores.max()), divmod(int(scores.argmax()), width)


def localize(
    scores: torch.Tensor,
    target_size: torch.Tensor | Sequence[float],
    previous: Sequence[float],
    cell_size: float,
    params: LocalizationParams,
) -> Localization:
    """Classify a score map (H, W); ``target_size`` (w, h) and ``cell_size`` in the same units (e.g. crop pixels),
    ``previous`` the previous target centre in cells (row, col, fractional)."""
    if scores.dim() != 2:
        raise FusionAdapterError(f"scores must be one map (H, W), got shape {tuple(scores.shape)}")
    rows, cols = scores.shape
    max1, idx1 = peak(scores)
    if max1 < params.target_not_found_threshold:
        return Localization("not_found", idx1, max1)
    target_size = target_size if isinstance(target_size, torch.Tensor) else torch.tensor(target_size)
    neigh = params.target_neighborhood_scale * target_size / cell_size  # (w, h) in cells
    top = max(round(idx1[0] - float(neigh[1]) / 2), 0)
    bottom = min(round(idx1[0] + float(neigh[1]) / 2 + 1), rows)
    left = max(round(idx1[1] - float(neigh[0]) / 2), 0)
    right = min(round(idx1[1] + float(neigh[0]) / 2 + 1), cols)
    masked = scores.clone()
    masked[top:bottom, left:right] = 0
    max2, idx2 = peak(masked)
    if max2 > params.distractor_threshold * max1:
        prev = torch.tensor([float(previous[0]), float(previous[1])])
        d1 = float(torch.linalg.vector_norm(torch.tensor(idx1, dtype=torch.float32) - prev))
        d2 = float(torch.linalg.vector_norm(torch.tensor(idx2, dtype=torch.float32) - prev))
        threshold = params.displacement_scale * math.sqrt(rows * cols) / 2
        if d2 > threshold and d1 < threshold:
            return Localization("hard_negative", idx1, max1, idx2, max2)
        if d2 < threshold and d1 > threshold:
            return Localization("hard_negative", idx2, max1, idx2, max2)
        return Localization("uncertain", idx1, max1, idx2, max2)
    if max2 > params.hard_negative_threshold * max1 and max2 > params.target_not_found_threshold:
        return Localization("hard_negative", idx1, max1, idx2, max2)
    return Localization("normal", idx1, max1, idx2, max2)
