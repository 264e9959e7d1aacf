"""Crops and augmentation of frame triplets into the batch a tracker's training objective reads.

Each frame is cut to a square search region around its (jittered) target box as the tracker
binding's :class:`~fusion_adapter.CropSettings` say: ``search_area_factor`` times the box's
geometric-mean size, resampled to ``crop_size`` pixels, with the settings' centre and scale jitter
per frame role (pytracking's convention). The crops end normalised as the binding's
:class:`~fusion_adapter.ImageNormalization` says, ready for the objective.

The work is split so that nothing is resampled one image at a time. ``TripletDataset.__getitem__``
(a DataLoader worker) decodes the frames, draws every random parameter from the sample's own
generator and slices out the region each crop needs as uint8 (plain array slicing; regions larger
than twice the crop are subsampled by an integer stride). :class:`TripletCollate` then pads the
regions of the whole batch into one tensor and does the crops (one kornia ``warp_affine``) and the
augmentation (kornia grayscale, saturation and Gaussian blur, brightness jitter, horizontal flip) and the
normalisation on it at once.
Out-of-image parts of a crop are zero, as in pytracking.

With ``aux_channels`` C > 0 (a fused network whose side branches read a second sensor) the frames are
stacked H x W x (3 + C) and every channel is cut, warped, blurred and flipped together; the photometric
jitter (grayscale, brightness, saturation) and the normalisation touch the RGB channels only, and the aux
channels end as uint8 / 255 (the side-branch contract, :mod:`fusion_adapter.side.base`). Without it the
RGB channels of stacked frames are used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import kornia
import numpy as np
import torch
import torch.utils.data

from ..binding import CropSettings, ImageNormalization
from ..errors import FusionAdapterError
from .sampling import EpochBatchIndices, TripletSampler, sample_rng
from .sequence import FrameReadError


@dataclass(frozen=True)
class Augmentation:
    """Photometric and geometric augmentation of training crops (defaults: pytracking's training
    transforms, grayscale 5%, brightness 0.2, horizontal flip 50%; no saturation jitter, no blur).

    ``flip`` is the probability of mirroring all frames of a sample, ``grayscale`` of turning all of
    them gray, ``brightness`` and ``saturation`` the half-widths of per-frame multiplicative jitters
    (factor uniform in [1 - x, 1 + x]), ``blur`` the per-frame probability of a Gaussian blur with
    sigma drawn from ``blur_sigma``.
    """

    brightness: float = 0.2
    saturation: float = 0.0
    grayscale: float = 0.05
    flip: float = 0.5
    blur: float = 0.0
    blur_sigma: tuple[float, float] = (0.2, 1.5)

    def __post_init__(self) -> None:
        for name in ("grayscale", "flip", "blur"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise FusionAdapterError(f"augmentation {name} is a probability in [0, 1], got {value}")
        for name in ("brightness", "saturation"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise FusionAdapterError(f"augmentation {name} must be in [0, 1), got {getattr(self, name)}")
        low, high = (float(v) for v in self.blur_sigma)
        if not 0.0 < low <= high:
            raise FusionAdapterError(
                f"augmentation blur_sigma must be (low, high) with 0 < low <= high, got {self.blur_sigma}"
            )
        object.__setattr__(self, "blur_sigma", (low, high))


def jittered_crop_box(
    box: np.ndarray, settings: CropSettings, mode: str, rng: np.random.Generator
) -> tuple[float, float, float]:
    """(x0, y0, side) of the square search region of ``box`` (x, y, w, h) in ``mode`` 'train' or 'test'."""
    size = np.asarray(box[2:4], dtype=np.float64) * np.exp(rng.standard_normal(2) * settings.scale_jitter[mode])
    extent = math.sqrt(float(size[0] * size[1]))
    offset = extent * settings.center_jitter[mode] * (rng.random(2) - 0.5)
    cx = box[0] + 0.5 * box[2] + offset[0]
    cy = box[1] + 0.5 * box[3] + offset[1]
    side = extent * settings.search_area_factor
    return float(cx - 0.5 * side), float(cy - 0.5 * side), float(side)


def cut_region(frame: np.ndarray, x0: float, y0: float, side: float, crop_size: int) -> tuple[np.ndarray, np.ndarray]:
    """The part of ``frame`` the crop (x0, y0, side) needs, subsampled to under 2x the crop size, and the
    2x3 affine map from that region's pixel indices to the crop's."""
    height, width = frame.shape[:2]
    stride = max(1, int(side // crop_size))
    left = min(max(math.floor(x0) - stride, 0), width - 1)
    top = min(max(math.floor(y0) - stride, 0), height - 1)
    right = max(min(math.ceil(x0 + side) + stride, width), left + 1)
    bottom = max(min(math.ceil(y0 + side) + stride, height), top + 1)
    region = np.ascontiguousarray(frame[top:bottom:stride, left:right:stride])
    scale = crop_size / side
    # region pixel p is frame pixel left + stride*p, whose centre is at continuous x = left + stride*p + 0.5;
    # crop pixel u has its centre at x0 + (u + 0.5) / scale.
    affine = np.array(
        [
            [stride * scale, 0.0, (left + 0.5 - x0) * scale - 0.5],
            [0.0, stride * scale, (top + 0.5 - y0) * scale - 0.5],
        ]
    )
    return region, affine


class TripletDataset(torch.utils.data.Dataset):
    """Map-style dataset over ``(epoch, index)`` keys: decodes a sample's frames and prepares its crops
    (cut where ``crop`` says, normalised with ``normalization``: the tracker binding's settings);
    ``aux_channels`` second-sensor channels of stacked frames go along (module docstring)."""

    def __init__(
        self,
        sampler: TripletSampler,
        crop: CropSettings,
        normalization: ImageNormalization,
        augment: Augmentation | None = None,
        aux_channels: int = 0,
    ) -> None:
        self.sampler = sampler
        self.crop = crop
        self.normalization = normalization
        self.augment = augment or Augmentation()
        self.aux_channels = int(aux_channels)

    def __len__(self) -> int:
        return len(self.sampler)

    def __getitem__(self, key: tuple[int, int] | int) -> dict[str, Any]:
        epoch, index = key if isinstance(key, tuple) else (self.sampler.epoch, int(key))
        triplet = self.sampler.sample(index, epoch)
        sequence = self.sampler.sequence(triplet.dataset, triplet.sequence)
        rng = sample_rng(self.sampler.seed, epoch, index, stream=1)
        frames = triplet.train_frames + triplet.test_frames
        modes = ["train"] * len(triplet.train_frames) + ["test"] * len(triplet.test_frames)
        regions, affines, boxes = [], [], []
        for frame_index, mode in zip(frames, modes, strict=True):
            image = self._channels(sequence.frame(frame_index), sequence.name, frame_index)
            box = sequence.gt_boxes[frame_index]
            x0, y0, side = jittered_crop_box(box, self.crop, mode, rng)
            region, affine = cut_region(image, x0, y0, side, self.crop.crop_size)
            scale = self.crop.crop_size / side
            regions.append(region)
            affines.append(affine)
            boxes.append([(box[0] - x0) * scale, (box[1] - y0) * scale, box[2] * scale, box[3] * scale])
        aug = self.augment
        count = len(frames)
        return {
            "regions": regions,
            "affines": np.stack(affines),
            "boxes": np.asarray(boxes, dtype=np.float64),
            "num_train": len(triplet.train_frames),
            "flip": bool(rng.random() < aug.flip),
            "gray": bool(rng.random() < aug.grayscale),
            "brightness": rng.uniform(1.0 - aug.brightness, 1.0 + aug.brightness, size=count),
            "saturation": rng.uniform(1.0 - aug.saturation, 1.0 + aug.saturation, size=count),
            "blur_sigma": np.where(rng.random(count) < aug.blur, rng.uniform(*aug.blur_sigma, size=count), 0.0),
            "meta": {"dataset": triplet.dataset, "sequence": triplet.sequence, "frames": list(frames), "index": index},
        }


    def _channels(self, image: np.ndarray, sequence: str, frame: int) -> np.ndarray:
        """The frame's RGB channels, plus its aux channels when the fused network reads them: all of them, exactly
        as many as the branches read (never the first few of more, which would train on part of a JET map)."""
        wanted = 3 + self.aux_channels
        found = image.shape[2] if image.ndim == 3 else 1
        if found < 3 or (self.aux_channels and found != wanted):
            carried = f"{found - 3} aux channel(s)" if found > 3 else "no aux channels"
            raise FrameReadError(
                f"{sequence} frame {frame}: the frame carries {carried}, but the side branches read "
                f"{self.aux_channels}, so training needs stacked frames HxWx{wanted}; load the dataset with a "
                "second-sensor reader (e.g. kind 'depthtrack') in the form the branches read (depth form 'gray' "
                "gives 1 channel, 'jet' 3)"
            )
        return image if found == wanted else image[:, :, :wanted]


class TripletCollate:
    """Batches prepared samples: one padded uint8 tensor, one kornia warp for all crops, batched augmentation.

    Returns the objective's batch (see ``fa.binding``): ``train_images``/``test_images`` (F, B, 3 + C, S, S)
    normalised with ``normalization`` (C aux channels of stacked frames as uint8 / 255),
    ``train_boxes``/``test_boxes`` (F, B, 4) x, y, w, h in crop pixels, and ``meta`` (one dict per sample:
    dataset, sequence, frame indices) so that a failing batch can be named.
    """

    def __init__(self, crop_size: int, normalization: ImageNormalization) -> None:
        self.crop_size = int(crop_size)
        self.normalization = normalization

    def __call__(self, items: list[dict[str, Any]]) -> dict[str, Any]:
        num_train = items[0]["num_train"]
        frames = len(items[0]["regions"])
        regions = [r for item in items for r in item["regions"]]
        height = max(r.shape[0] for r in regions)
        width = max(r.shape[1] for r in regions)
        channels = regions[0].shape[2]
        canvas = torch.zeros(len(regions), height, width, channels, dtype=torch.uint8)
        for slot, region in zip(canvas, regions, strict=True):
            slot[: region.shape[0], : region.shape[1]] = torch.from_numpy(region)
        images = canvas.permute(0, 3, 1, 2).float().div_(255.0)
        affines = torch.from_numpy(np.concatenate([item["affines"] for item in items])).float()
        size = self.crop_size
        crops = kornia.geometry.transform.warp_affine(
            images, affines, (size, size), mode="bilinear", padding_mode="zeros", align_corners=True
        )
        boxes = torch.from_numpy(np.concatenate([item["boxes"] for item in items])).float()
        crops, boxes = self._augment(crops, boxes, items, frames)
        crops = self.normalization.stacked(crops.clamp_(0.0, 1.0))
        crops = crops.view(len(items), frames, channels, size, size).transpose(0, 1)
        boxes = boxes.view(len(items), frames, 4).transpose(0, 1)
        return {
            "train_images": crops[:num_train].contiguous(),
            "test_images": crops[num_train:].contiguous(),
            "train_boxes": boxes[:num_train].contiguous(),
            "test_boxes": boxes[num_train:].contiguous(),
            "meta": [item["meta"] for item in items],
        }

    def _augment(
        self, crops: torch.Tensor, boxes: torch.Tensor, items: list[dict[str, Any]], frames: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        gray, flip = (
            torch.tensor([bool(item[key]) for item in items]).repeat_interleave(frames) for key in ("gray", "flip")
        )
        rgb = crops[:, :3]
        if gray.any():
            rgb[gray] = kornia.color.rgb_to_grayscale(rgb[gray]).expand(-1, 3, -1, -1)
        brightness = torch.from_numpy(np.concatenate([item["brightness"] for item in items])).float()
        rgb = (rgb * brightness.view(-1, 1, 1, 1)).clamp_(0.0, 1.0)
        saturation = torch.from_numpy(np.concatenate([item["saturation"] for item in items])).float()
        if not torch.all(saturation == 1.0):
            rgb = kornia.enhance.adjust_saturation(rgb, saturation)
        crops = rgb if crops.shape[1] == 3 else torch.cat([rgb, crops[:, 3:]], 1)
        sigma = torch.from_numpy(np.concatenate([item["blur_sigma"] for item in items])).float()
        blurred = sigma > 0
        if blurred.any():
            chosen = sigma[blurred]
            kernel = 2 * math.ceil(3.0 * float(chosen.max())) + 1
            crops[blurred] = kornia.filters.gaussian_blur2d(crops[blurred], kernel, chosen[:, None].expand(-1, 2))
        if flip.any():
            crops[flip] = kornia.geometry.transform.hflip(crops[flip])
            boxes[flip, 0] = self.crop_size - boxes[flip, 0] - boxes[flip, 2]
        return crops, boxes


def make_loader(
    dataset: TripletDataset,
    batch_size: int,
    epoch: int,
    *,
    rank: int = 0,
    world_size: int = 1,
    num_workers: int = 0,
    pin_memory: bool = False,
    start_batch: int = 0,
) -> torch.utils.data.DataLoader:
    """The DataLoader of one epoch on one rank (its share of every global batch of ``batch_size``) from
    global batch ``start_batch`` on (a run resumed inside an epoch); ``pin_memory`` for fast
    asynchronous copies to a GPU."""
    indices = EpochBatchIndices(len(dataset), batch_size, epoch, rank, world_size, start_batch)
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=indices.per_rank,
        sampler=indices,
        num_workers=num_workers,
        pin_memory=pin_memory,
        collate_fn=TripletCollate(dataset.crop.crop_size, dataset.normalization),
        drop_last=False,
        persistent_workers=False,
        # samples draw from their own keyed generators; a private generator keeps the loader from
        # consuming the global torch RNG (which drives dropout) when it seeds its workers
        generator=torch.Generator().manual_seed(epoch),
    )
