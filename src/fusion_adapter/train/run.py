"""The run model the three trainers share: one settings core, one schedule factory, one rule for used folders,
one result type.

The adapter trainer (a recipe's steps), tracker pretraining and side-branch training are :class:`~.loop.Job`\\ s
of the one training loop. Around it, each job's settings derive from :class:`RunSettings` (the fields every run
has, written once, each job with its own defaults), its learning rate follows a :class:`Schedule` built by
one factory, the loop's ``run(resume=..., restart=...)`` is the one rule for an output folder that already holds
a run (refused unless the run is resumed or restarted, saying what is there), and what a finished run produced
is a :class:`RunResult` (each job's own result adds its product).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..errors import FusionAdapterError

__all__ = ["SCHEDULES", "RunResult", "RunSettings", "Schedule"]

#: The learning-rate schedules of :class:`Schedule`.
SCHEDULES: tuple[str, ...] = ("constant", "step", "cosine", "warmup-cosine", "one-cycle")


@dataclass(kw_only=True)
class RunSettings:
    """What every training run is set by: its length, batch size and the optimiser's learning rate and weight
    decay. A job's settings derive from it and give their own defaults."""

    epochs: int = 10
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 1e-4

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise self.invalid(f"{name} must be a positive integer, got {value!r}")
        if not self.lr > 0 or not self.weight_decay >= 0:
            raise self.invalid(f"lr must be > 0 and weight_decay >= 0, got {self.lr} and {self.weight_decay}")

    def invalid(self, message: str) -> FusionAdapterError:
        """The error a bad setting raises (a job's settings name themselves in it)."""
        return FusionAdapterError(f"{type(self).__name__}: {message}")


@dataclass(frozen=True)
class Schedule:
    """A learning-rate schedule over a run of ``epochs`` x ``steps_per_epoch`` optimiser steps.

    ``constant``; ``step``: times ``gamma`` every ``step_size`` epochs; ``cosine``: cosine annealing per epoch to
    0; ``warmup-cosine``: linear warm-up over ``warmup_steps`` steps, then cosine decay per step to
    ``final_fraction`` of the peak; ``one-cycle``: torch's OneCycleLR over every step, rising to the peak over
    ``peak_fraction`` of them.
    """

    kind: str = "constant"
    step_size: int = 10
    gamma: float = 0.2
    warmup_steps: int = 0
    final_fraction: float = 0.0
    peak_fraction: float = 0.3

    def __post_init__(self) -> None:
        if self.kind not in SCHEDULES:
            raise FusionAdapterError(f"schedule {self.kind!r} is unknown; choose one of {', '.join(SCHEDULES)}")
        if self.step_size < 1 or self.warmup_steps < 0 or not 0.0 <= self.final_fraction <= 1.0:
            raise FusionAdapterError(
                "a schedule needs step_size >= 1, warmup_steps >= 0 and final_fraction in [0, 1], got "
                f"{self.step_size}, {self.warmup_steps} and {self.final_fraction}"
            )

    @property
    def interval(self) -> str:
        """When the scheduler steps: after each ``"epoch"`` or each optimiser ``"step"``."""
        return "epoch" if self.kind in ("constant", "step", "cosine") else "step"

    def factor(self, step: int, total_steps: int) -> float:
        """The ``warmup-cosine`` learning rate of step ``step`` (0-based) as a fraction of the peak."""
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        progress = min(1.0, (step - self.warmup_steps) / max(1, total_steps - self.warmup_steps))
        return self.final_fraction + (1.0 - self.final_fraction) * 0.5 * (1.0 + math.cos(math.pi * progress))

    def build(
        self, optimizer: torch.optim.Optimizer, epochs: int, steps_per_epoch: int
    ) -> torch.optim.lr_scheduler.LRScheduler:
        """The torch scheduler of this schedule for ``optimizer`` (step it every :attr:`interval`)."""
        schedulers = torch.optim.lr_scheduler
        if self.kind == "step":
            return schedulers.StepLR(optimizer, step_size=self.step_size, gamma=self.gamma)
        if self.kind == "cosine":
            return schedulers.CosineAnnealingLR(optimizer, T_max=epochs)
        if self.kind == "warmup-cosine":
            total = epochs * steps_per_epoch
            return schedulers.LambdaLR(optimizer, lambda step: self.factor(step, total))
        if self.kind == "one-cycle":
            peaks = [group["lr"] for group in optimizer.param_groups]
            return schedulers.OneCycleLR(
                optimizer, max_lr=peaks, total_steps=max(1, epochs * steps_per_epoch), pct_start=self.peak_fraction
            )
        return schedulers.ConstantLR(optimizer, factor=1.0, total_iters=0)


@dataclass
class RunResult:
    """What a finished (or stopped, ``complete`` False) training run produced: its folder, its length and losses.
    Each trainer's result adds where its product went."""

    out_dir: Path
    epochs: int
    steps: int
    final_losses: dict[str, float] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)
    complete: bool = True
