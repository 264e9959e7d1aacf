"""Training losses shared by tracker families (score-map losses that are no family's own).

``lbhinge_loss`` is the target-classification loss pytracking trains DiMP and ToMP with: a mean-squared error in
which background cells (label under a threshold) only pay for positive scores.
"""

from __future__ import annotations

import torch

__all__ = ["lbhinge_loss"]


def lbhinge_loss(prediction: torch.Tensor, label: torch.Tensor, threshold: float = 0.05) -> torch.Tensor:
    """Hinge-like MSE of a score map against its Gaussian label: where ``label < threshold`` the cell is
    background and only ``relu(prediction)`` is penalised (towards 0); elsewhere the score regresses the label."""
    background = label < threshold
    clipped = torch.where(background, torch.relu(prediction), prediction)
    target = torch.where(background, torch.zeros_like(label), label)
    return torch.mean((clipped - target) ** 2)
