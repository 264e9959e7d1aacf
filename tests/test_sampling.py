"""Frame-triplet sampling: visible frames only, within the gap, causal order, weighted mixing, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_adapter.data.dataset import Dataset
from fusion_adapter.data.sampling import EpochBatchIndices, SamplingError, TripletSampler, usable_frames
from fusion_adapter.data.sequence import TrackingSequence


class ArrayFrames:
    """In-memory frames: frame i is filled with the value i."""

    def __init__(self, count: int, height: int = 48, width: int = 64) -> None:
        self.count, self.height, self.width = count, height, width

    def __len__(self) -> int:
        return self.count

    def read(self, index: int) -> np.ndarray:
        return np.full((self.height, self.width, 3), index % 256, np.uint8)

    def __iter__(self):
        return (self.read(i) for i in range(self.count))


def make_sequence(name: str, count: int, absent: list[int] = (), box=(10.0, 12.0, 16.0, 12.0)) -> TrackingSequence:
    flags = np.zeros(count, bool)
    flags[list(absent)] = True
    return TrackingSequence(name, ArrayFrames(count), np.tile(np.array(box), (count, 1)), flags)


def make_dataset(name: str, sequences: list[TrackingSequence]) -> Dataset:
    return Dataset(name, sequences)


def test_triplets_use_visible_frames_within_the_gap_in_causal_order():
    absent = [0, 1, 5, 6, 7, 20]
    seq = make_sequence("a_1", 40, absent)
    sampler = TripletSampler([make_dataset("d", [seq])], max_gap=6, samples_per_epoch=300, seed=3)
    for index in range(300):
        triplet = sampler.sample(index)
        frames = triplet.train_frames + triplet.test_frames
        assert len(triplet.train_frames) == 2 and len(triplet.test_frames) == 1
        assert not set(frames) & set(absent)
        assert max(frames) - min(frames) <= 6
        assert list(frames) == sorted(frames)
        assert len(set(frames)) == 3  # enough usable frames in every window: no repeats


def test_short_sequences_repeat_frames_and_invalid_boxes_are_skipped():
    seq = make_sequence("short_1", 3, absent=[1])
    seq.gt_boxes[2, 2] = 0.0  # no area: unusable
    assert usable_frames(seq).tolist() == [0]
    sampler = TripletSampler([make_dataset("d", [seq])], samples_per_epoch=5)
    assert sampler.sample(0).train_frames == (0, 0) and sampler.sample(0).test_frames == (0,)


def test_samples_depend_only_on_seed_epoch_and_index():
    datasets = [make_dataset("d", [make_sequence(f"s_{i}", 50) for i in range(5)])]
    a = TripletSampler(datasets, samples_per_epoch=20, seed=1)
    b = TripletSampler(datasets, samples_per_epoch=20, seed=1)
    b.sample(7)  # drawing other samples first changes nothing
    assert [a.sample(i) for i in range(20)] == [b.sample(i) for i in range(20)]
    assert [a.sample(i, epoch=1) for i in range(20)] != [a.sample(i, epoch=0) for i in range(20)]
    assert [TripletSampler(datasets, samples_per_epoch=20, seed=2).sample(i) for i in range(20)] != [
        a.sample(i) for i in range(20)
    ]


def test_datasets_are_mixed_by_weight():
    first = make_dataset("first", [make_sequence("x_1", 30)])
    second = make_dataset("second", [make_sequence("y_1", 30), make_sequence("y_2", 30)])
    sampler = TripletSampler([first, second], [3.0, 1.0], samples_per_epoch=2000)
    share = np.mean([sampler.sample(i).dataset == "first" for i in range(2000)])
    assert 0.70 < share < 0.80
    only = TripletSampler([first, second], [0.0, 1.0], samples_per_epoch=50)
    assert {only.sample(i).dataset for i in range(50)} == {"second"}


def test_bad_input_is_refused_with_the_fix():
    hidden = make_dataset("hidden", [make_sequence("h_1", 4, absent=[0, 1, 2, 3])])
    with pytest.raises(SamplingError, match="no sequence with a visible"):
        TripletSampler([hidden])
    with pytest.raises(SamplingError, match="one weight per dataset"):
        TripletSampler([hidden], [1.0, 2.0])
    with pytest.raises(SamplingError, match="no training datasets"):
        TripletSampler([])
    sampler = TripletSampler([make_dataset("d", [make_sequence("s_1", 9)])], seed=4)
    with pytest.raises(SamplingError, match="seed=5"):
        sampler.load_state_dict({"seed": 5, "epoch": 2, "samples_per_epoch": 4000})
    sampler.load_state_dict({"seed": 4, "epoch": 2, "samples_per_epoch": 4000})
    assert sampler.epoch == 2


def test_datasets_sharing_a_name_are_refused():
    # Samples name their dataset; two datasets of one name once sent lookups to the wrong one.
    first = make_dataset("totb[classes:Opaque*]", [make_sequence("OpaqueBall_1", 6)])
    second = make_dataset("totb[classes:Opaque*]", [make_sequence("OpaqueBox_1", 6)])
    with pytest.raises(SamplingError, match="share a name.*own name"):
        TripletSampler([first, second])


def test_rank_shares_of_a_batch_make_up_the_single_process_batch():
    single = list(EpochBatchIndices(10, 4, epoch=3))
    assert single == [(3, i) for i in range(8)]  # the incomplete last batch is dropped
    ranks = [list(EpochBatchIndices(10, 4, epoch=3, rank=r, world_size=2)) for r in range(2)]
    assert ranks[0] == [(3, 0), (3, 1), (3, 4), (3, 5)] and ranks[1] == [(3, 2), (3, 3), (3, 6), (3, 7)]
    with pytest.raises(SamplingError, match="multiple of the number of processes"):
        EpochBatchIndices(10, 3, epoch=0, world_size=2)
    with pytest.raises(SamplingError, match="smaller than one batch"):
        EpochBatchIndices(2, 4, epoch=0)
