"""Crops and augmentation: box geometry in crop pixels, jitter bounds, batched kornia ops, worker invariance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fusion_adapter import IMAGENET, CropSettings, ImageNormalization
from fusion_adapter.data.dataset import Dataset
from fusion_adapter.data.processing import (
    Augmentation,
    TripletCollate,
    TripletDataset,
    cut_region,
    make_loader,
)
from fusion_adapter.data.sampling import TripletSampler
from fusion_adapter.data.sequence import TrackingSequence

NO_JITTER = {"train": 0.0, "test": 0.0}
NO_AUGMENT = Augmentation(brightness=0.0, grayscale=0.0, flip=0.0, blur=0.0)
RAW = ImageNormalization((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))  # crops stay in [0, 1], as the pixel checks below want


class BoxFrames:
    """Black frames with a white target rectangle at the sequence's box."""

    def __init__(self, boxes: np.ndarray, height: int = 240, width: int = 320) -> None:
        self.boxes, self.height, self.width = boxes, height, width

    def __len__(self) -> int:
        return len(self.boxes)

    def read(self, index: int) -> np.ndarray:
        frame = np.zeros((self.height, self.width, 3), np.uint8)
        x, y, w, h = (int(v) for v in self.boxes[index])
        frame[y : y + h, x : x + w] = (255, 160, 60)
        return frame

    def __iter__(self):
        return (self.read(i) for i in range(len(self)))


def box_dataset(boxes: list[tuple[float, float, float, float]], name: str = "box_1") -> Dataset:
    array = np.array(boxes, dtype=np.float64)
    return Dataset("boxes", [TrackingSequence(name, BoxFrames(array), array, np.zeros(len(array), bool))])


def white_extent(image: torch.Tensor) -> tuple[int, int, int, int]:
    ys, xs = torch.nonzero(image[0] > 0.5, as_tuple=True)
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


@pytest.mark.parametrize("search_area", [2.0, 5.0, 12.0])
def test_crop_puts_the_target_where_its_box_says(search_area):
    data = box_dataset([(100, 80, 40, 30)] * 6)
    crop = CropSettings(64, search_area, NO_JITTER, NO_JITTER)
    dataset = TripletDataset(TripletSampler([data], samples_per_epoch=2), crop, RAW, NO_AUGMENT)
    batch = TripletCollate(64, RAW)([dataset[(0, 0)], dataset[(0, 1)]])
    assert batch["train_images"].shape == (2, 2, 3, 64, 64) and batch["test_images"].shape == (1, 2, 3, 64, 64)
    assert batch["train_boxes"].shape == (2, 2, 4) and batch["train_images"].dtype == torch.float32
    x, y, w, h = batch["test_boxes"][0, 0].tolist()
    side = 64 / search_area / np.sqrt(40 * 30)  # crop pixels per frame pixel
    assert w == pytest.approx(40 * side, rel=1e-5) and h == pytest.approx(30 * side, rel=1e-5)
    assert x + w / 2 == pytest.approx(32, abs=1e-4) and y + h / 2 == pytest.approx(32, abs=1e-4)
    x0, y0, x1, y1 = white_extent(batch["test_images"][0, 0])
    assert abs(x0 - x) <= 1 and abs(x1 - (x + w)) <= 1 and abs(y0 - y) <= 1 and abs(y1 - (y + h)) <= 1


def test_large_regions_are_subsampled_before_the_batched_warp():
    frame = np.zeros((400, 600, 3), np.uint8)
    region, affine = cut_region(frame, 10.0, 20.0, 350.0, 64)
    assert max(region.shape[:2]) < 2 * 64 + 4
    assert affine[0, 0] == pytest.approx(5 * 64 / 350)  # stride 5


def test_out_of_image_parts_are_zero_and_crops_near_borders_work():
    data = box_dataset([(0, 0, 30, 30)] * 4)
    crop = CropSettings(48, 4.0, NO_JITTER, NO_JITTER)
    dataset = TripletDataset(TripletSampler([data], samples_per_epoch=1), crop, RAW, NO_AUGMENT)
    image = TripletCollate(48, RAW)([dataset[(0, 0)]])["test_images"][0, 0]
    assert float(image[:, :10, :10].abs().max()) == 0.0  # left of and above the frame
    assert float(image[0, 24, 24]) == pytest.approx(1.0)  # the target, at the crop centre


def test_test_frames_get_centre_and_scale_jitter_within_bounds():
    data = box_dataset([(140, 100, 40, 40)] * 30)
    crop = CropSettings(96, 5.0, {"train": 0.0, "test": 4.5}, {"train": 0.0, "test": 0.5})
    dataset = TripletDataset(TripletSampler([data], samples_per_epoch=64), crop, RAW, NO_AUGMENT)
    batch = TripletCollate(96, RAW)([dataset[(0, i)] for i in range(64)])
    train_centres = batch["train_boxes"][..., :2] + batch["train_boxes"][..., 2:] / 2
    assert torch.allclose(train_centres, torch.full_like(train_centres, 48.0), atol=1e-3)
    test = batch["test_boxes"][0]
    offsets = test[:, :2] + test[:, 2:] / 2 - 48.0
    assert offsets.abs().max() > 5.0  # jittered ...
    # ... by at most 0.5 * 4.5 * sqrt(jittered area); in crop pixels that is 0.5 * 4.5 * 96 / 5
    assert offsets.abs().max() <= 0.5 * 4.5 * 96 / 5 + 1e-3
    assert test[:, 2].std() > 1.0  # scale jitter changes the box size in the crop


def test_augmentation_runs_batched_and_keeps_boxes_consistent():
    data = box_dataset([(60, 50, 50, 30)] * 8)
    crop = CropSettings(64, 3.0, NO_JITTER, NO_JITTER)
    always = Augmentation(brightness=0.0, grayscale=1.0, flip=1.0, blur=1.0, blur_sigma=(1.0, 1.0))
    plain = TripletDataset(TripletSampler([data], samples_per_epoch=2), crop, RAW, NO_AUGMENT)
    augmented = TripletDataset(TripletSampler([data], samples_per_epoch=2), crop, RAW, always)
    a = TripletCollate(64, RAW)([plain[(0, 0)], plain[(0, 1)]])
    b = TripletCollate(64, RAW)([augmented[(0, 0)], augmented[(0, 1)]])
    assert torch.allclose(b["train_images"][:, :, 0], b["train_images"][:, :, 1])  # gray
    flipped_x = 64 - a["train_boxes"][..., 0] - a["train_boxes"][..., 2]
    assert torch.allclose(b["train_boxes"][..., 0], flipped_x, atol=1e-4)
    rgb = a["train_images"]
    gray = 0.299 * rgb[:, :, 0] + 0.587 * rgb[:, :, 1] + 0.114 * rgb[:, :, 2]
    # blurred, so not equal pixel for pixel, but the same mass in the mirrored place
    assert torch.allclose(b["train_images"][:, :, 0].sum((-1, -2)), gray.flip(-1).sum((-1, -2)), rtol=0.02)
    bright = Augmentation(brightness=0.5, saturation=0.5, grayscale=0.0, flip=0.0, blur=0.0)
    c = TripletCollate(64, RAW)([TripletDataset(TripletSampler([data], samples_per_epoch=1), crop, RAW, bright)[(0, 0)]])
    assert float(c["train_images"].max()) <= 1.0 and not torch.allclose(
        c["train_images"][:, 0], a["train_images"][:, 0]
    )


def test_loader_batches_do_not_depend_on_the_number_of_workers():
    data = box_dataset([(60 + 3 * i, 50, 40, 30) for i in range(12)])
    crop = CropSettings(48, 4.0, {"train": 0.0, "test": 4.5}, {"train": 0.0, "test": 0.5})
    dataset = TripletDataset(TripletSampler([data], samples_per_epoch=8, seed=5), crop, RAW, Augmentation(flip=0.5))
    serial = list(make_loader(dataset, 4, epoch=1, num_workers=0))
    parallel = list(make_loader(dataset, 4, epoch=1, num_workers=2))
    assert len(serial) == len(parallel) == 2
    for x, y in zip(serial, parallel, strict=True):
        for key in ("train_images", "test_images", "train_boxes", "test_boxes"):
            assert torch.equal(x[key], y[key])
        assert x["meta"] == y["meta"]


def test_crop_settings_and_normalisation_come_from_the_tracker_binding():
    import fusion_adapter as fa

    binding = fa.trackers.get("tomp_tiny")
    settings = binding.crop
    assert settings.crop_size == binding.objective.crop_size and settings.search_area_factor == 5.0
    assert settings.center_jitter == {"train": 0.0, "test": 4.5} and settings.scale_jitter["test"] == 0.5
    assert binding.normalization == IMAGENET
    with pytest.raises(ValueError, match="keys 'train' and 'test'"):
        CropSettings(64, 5.0, {"test": 1.0})
    with pytest.raises(ValueError, match="probability"):
        Augmentation(flip=1.5)


def test_crops_leave_the_collate_normalised_for_the_backbone():
    data = box_dataset([(100, 80, 40, 30)] * 6)
    crop = CropSettings(32, 4.0)
    raw = TripletDataset(TripletSampler([data], samples_per_epoch=1), crop, RAW, NO_AUGMENT)
    normalised = TripletDataset(TripletSampler([data], samples_per_epoch=1), crop, IMAGENET, NO_AUGMENT)
    a = TripletCollate(32, RAW)([raw[(0, 0)]])["test_images"]
    b = TripletCollate(32, IMAGENET)([normalised[(0, 0)]])["test_images"]
    torch.testing.assert_close(b, IMAGENET(a))
