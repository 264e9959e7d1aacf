"""Training samples: frame triplets (train frames + test frames of one sequence) mixed over datasets.

Every sample is a pure function of ``(seed, epoch, index)``: its generator is seeded from those three
numbers, so the same sample comes out whatever the number of DataLoader workers, the number of
distributed ranks or where a run was resumed. Within a sequence only frames where the target is
visible and annotated are used; all frames of a sample lie within ``max_gap`` frames of each other
and the train frames come first (train frames never follow the test frame).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch.utils.data

from ..errors import FusionAdapterError, UnknownNameError
from .dataset import Dataset
from .sequence import TrackingSequence


class SamplingError(FusionAdapterError):
    """Training data that cannot be sampled (no usable sequences, bad weights, ...)."""


@dataclass(frozen=True)
class Triplet:
    """Which frames of which sequence one training sample uses."""

    dataset: str
    sequence: str
    train_frames: tuple[int, ...]
    test_frames: tuple[int, ...]


def sample_rng(seed: int, epoch: int, index: int, stream: int = 0) -> np.random.Generator:
    """The generator of one sample (``stream`` separates its uses: frame choice, crops, augmentation)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(epoch), int(index), int(stream)])


def usable_frames(sequence: TrackingSequence) -> np.ndarray:
    """Indices of the frames a sample may use: the target is visible and its box has an area."""
    count = min(len(sequence), len(sequence.gt_boxes))
    ok = sequence.visible[:count] & ~sequence.invalid[:count]
    return np.flatnonzero(ok)


class TripletSampler:
    """Draws ``samples_per_epoch`` frame triplets per epoch from ``datasets`` mixed by ``weights``.

    A sample first picks a dataset (probability proportional to its weight), then a sequence of it
    uniformly, then ``num_train_frames + num_test_frames`` usable frames within a window of
    ``max_gap`` frames (without repetition when the window has enough of them).
    """

    def __init__(
        self,
        datasets: Sequence[Dataset],
        weights: Sequence[float] | None = None,
        *,
        num_train_frames: int = 2,
        num_test_frames: int = 1,
        max_gap: int = 200,
        samples_per_epoch: int = 4000,
        seed: int = 0,
    ) -> None:
        if not datasets:
            raise SamplingError("no training datasets were given; list at least one under [[data.datasets]]")
        weights = [1.0] * len(datasets) if weights is None else [float(w) for w in weights]
        if len(weights) != len(datasets):
            raise SamplingError(f"{len(weights)} weights for {len(datasets)} datasets; give one weight per dataset")
        if any(not math.isfinite(w) or w < 0 for w in weights) or sum(weights) <= 0:
            raise SamplingError(f"dataset weights must be non-negative with a positive sum, got {weights}")
        if num_train_frames < 1 or num_test_frames < 1:
            raise SamplingError("a sample needs at least one train frame and one test frame")
        if max_gap < 0:
            raise SamplingError(f"max_gap must be >= 0, got {max_gap}")
        if samples_per_epoch < 1:
            raise SamplingError(f"samples_per_epoch must be positive, got {samples_per_epoch}")
        self.num_train_frames = int(num_train_frames)
        self.num_test_frames = int(num_test_frames)
        self.max_gap = int(max_gap)
        self.samples_per_epoch = int(samples_per_epoch)
        self.seed = int(seed)
        self.epoch = 0
        self.names = [d.name for d in datasets]
        repeated = sorted({n for n in self.names if self.names.count(n) > 1})
        if repeated:
            raise SamplingError(
                f"datasets {repeated} share a name, so their samples could not be told apart; give each its "
                "own name (Dataset.filter(keep, name=...); a recipe names them after its [[data.datasets]])"
            )
        self.sequences: list[list[tuple[TrackingSequence, np.ndarray]]] = []
        for dataset in datasets:
            kept = [(s, f) for s in dataset for f in [usable_frames(s)] if len(f)]
            self.sequences.append(kept)
        empty = [d.name for d, kept, w in zip(datasets, self.sequences, weights, strict=True) if not kept and w > 0]
        if empty:
            raise SamplingError(
                f"dataset(s) {empty} have no sequence with a visible, annotated frame after filtering (split, "
                "absent frames); check the dataset root and split, or set their weight to 0"
            )
        total = sum(weights)
        self.probabilities = np.array([w / total for w in weights])

    def __len__(self) -> int:
        return self.samples_per_epoch

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose samples :meth:`sample` returns by default."""
        self.epoch = int(epoch)

    def sample(self, index: int, epoch: int | None = None) -> Triplet:
        """The ``index``-th sample of ``epoch`` (default: the current epoch)."""
        epoch = self.epoch if epoch is None else epoch
        rng = sample_rng(self.seed, epoch, index, stream=0)
        which = int(rng.choice(len(self.sequences), p=self.probabilities))
        sequence, frames = self.sequences[which][int(rng.integers(len(self.sequences[which])))]
        needed = self.num_train_frames + self.num_test_frames
        start = int(frames[int(rng.integers(len(frames)))])
        start = max(int(frames[0]), min(start, int(frames[-1]) - self.max_gap))
        window = frames[(frames >= start) & (frames <= start + self.max_gap)]
        chosen = np.sort(rng.choice(window, size=needed, replace=len(window) < needed))
        return Triplet(
            dataset=self.names[which],
            sequence=sequence.name,
            train_frames=tuple(int(f) for f in chosen[: self.num_train_frames]),
            test_frames=tuple(int(f) for f in chosen[self.num_train_frames :]),
        )

    def sequence(self, dataset: str, name: str) -> TrackingSequence:
        """The sequence a :class:`Triplet` refers to."""
        for sequence, _ in self.sequences[self.names.index(dataset)]:
            if sequence.name == name:
                return sequence
        raise UnknownNameError(f"no usable sequence {name!r} in dataset {dataset!r}")

    def state_dict(self) -> dict[str, int]:
        """Everything the sampler's randomness depends on (the per-sample generators are derived from it)."""
        return {"seed": self.seed, "epoch": self.epoch, "samples_per_epoch": self.samples_per_epoch}

    def load_state_dict(self, state: dict[str, int]) -> None:
        """Restore :meth:`state_dict`; refuses a state drawn under another seed or epoch size."""
        for key in ("seed", "samples_per_epoch"):
            if int(state[key]) != getattr(self, key):
                raise SamplingError(
                    f"sampler state has {key}={int(state[key])} but this sampler uses {getattr(self, key)}; "
                    "resume with the recipe the run was started with"
                )
        self.epoch = int(state["epoch"])


class EpochBatchIndices(torch.utils.data.Sampler):
    """``(epoch, index)`` pairs of one rank's share of every global batch of an epoch, from ``start`` on.

    Global batch ``k`` holds indices ``k*B .. k*B+B-1``; rank ``r`` of ``W`` takes the ``r``-th slice
    of ``B / W`` of them, so the union over ranks is the batch a single process would see.
    Incomplete last batches are dropped; batches before ``start`` are skipped (a resumed epoch).
    """

    def __init__(
        self, samples_per_epoch: int, batch_size: int, epoch: int, rank: int = 0, world_size: int = 1, start: int = 0
    ) -> None:
        if batch_size % world_size:
            raise SamplingError(
                f"batch_size {batch_size} is not divisible by the {world_size} processes; choose a batch size "
                "that is a multiple of the number of processes"
            )
        if samples_per_epoch < batch_size:
            raise SamplingError(
                f"samples_per_epoch ({samples_per_epoch}) is smaller than one batch ({batch_size}); raise it"
            )
        self.per_rank = batch_size // world_size
        self.batch_size = batch_size
        self.num_batches = samples_per_epoch // batch_size
        if not 0 <= start <= self.num_batches:
            raise SamplingError(f"start batch {start} is outside the epoch's {self.num_batches} batches")
        self.start = int(start)
        self.epoch, self.rank = int(epoch), int(rank)

    def __len__(self) -> int:
        return (self.num_batches - self.start) * self.per_rank

    def __iter__(self) -> Iterator[tuple[int, int]]:
        for batch in range(self.start, self.num_batches):
            first = batch * self.batch_size + self.rank * self.per_rank
            for index in range(first, first + self.per_rank):
                yield (self.epoch, index)
