"""Train a side branch to segment the target (transparent, camouflaged, or seen in depth) on per-frame masks.

The data are the sequences of a dataset kind's reader (``fa.data.load_dataset``) that have masks, as the
synthetic benchmarks write them: TOTB-style ``<root>/<Class>/<Class>_<N>/img/00001.jpg`` with ``mask/00001.png``
(uint8, 0 background, 255 object), DepthTrack-style ``<root>/<seq>/color/00000001.jpg`` with
``depth/00000001.png`` (16-bit millimetres) and ``mask/00000001.png``, or LasHeR-style
``<root>/<seq>/visible/v000000.jpg`` with ``infrared/i000000.png`` and ``mask/000000.png``; ``include`` patterns
are a ``names:`` split of the same readers. :data:`BRANCHES` says what each trainable branch is built from, what
it reads and which kind its data are by default: RGB branches get the frames in the tracker's normalisation,
depth and thermal branches the stacked frames' aux channels, prepared by the readers themselves
(:class:`~fusion_adapter.data.multimodal.DepthPreprocessing`, :class:`~fusion_adapter.data.multimodal.
ThermalPreprocessing`; infrared registered by the sequence's ``infrared_offset.txt``), as uint8 x ``AUX_SCALE``,
so a branch trains on exactly what it will track with, and learns the object mask from that sensor alone.
Sequences, not frames, are split into training and held-out sets, so the reported mIoU (mean over
background and object of the IoU accumulated over the held-out frames) measures frames of unseen
sequences. A small segmentation head on the branch's features exists only for training; it is saved
under ``seg_head.*`` and ignored when the branch loads.
"""

from __future__ import annotations

import logging
import random
import shlex
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import kornia
import kornia.augmentation as K
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..binding import IMAGENET
from ..data import TrackingSequence, apply_split, load_dataset
from ..data.multimodal import DepthPreprocessing, ThermalPreprocessing
from ..errors import FusionAdapterError, MissingFileError
from ..train.loop import Job, Optimization, TrainingLoop
from ..train.run import RunResult, RunSettings, Schedule
from .base import AUX_SCALE, SideBranch, side_input_of
from .depth import TINY as DEPTH_TINY
from .depth import DepthResNetBranch
from .thermal import ThermalResNetBranch
from .trans2seg import MEDIUM, TINY, Trans2SegBranch

logger = logging.getLogger("fusion_adapter.train")

Reads = Literal["rgb", "depth", "thermal"]
#: The reader options that say how each kind of input's frames are prepared.
_SENSOR_OPTION = {"depth": "depth", "thermal": "thermal"}


@dataclass(frozen=True)
class TrainableBranch:
    """A branch train-side trains: its factory (given the run's options, returns it unfrozen), what it reads
    (``"rgb"``, ``"depth"`` or ``"thermal"`` frames), what its masks show (for the log) and the dataset kind its
    data are by default (``--kind`` chooses another)."""

    build: Callable[[SideTrainConfig], SideBranch]
    reads: Reads
    target: str
    kind: str


def _depth_tiny(config: SideTrainConfig) -> SideBranch:
    return DepthResNetBranch(DEPTH_TINY, aux_channels=config.depth_preprocessing.channels, frozen=False)


def _thermal_tiny(config: SideTrainConfig) -> SideBranch:
    return ThermalResNetBranch(DEPTH_TINY, aux_channels=1, frozen=False)


#: The branches `fusion-adapter train-side --branch NAME` trains.
BRANCHES: dict[str, TrainableBranch] = {
    "trans2seg_tiny": TrainableBranch(
        lambda c: Trans2SegBranch(TINY, frozen=False), "rgb", "transparent object", "totb"
    ),
    "trans2seg": TrainableBranch(lambda c: Trans2SegBranch(MEDIUM, frozen=False), "rgb", "transparent object", "totb"),
    "camouflage_tiny": TrainableBranch(
        lambda c: Trans2SegBranch(TINY, frozen=False), "rgb", "camouflaged target", "depthtrack"
    ),
    "depth_tiny": TrainableBranch(_depth_tiny, "depth", "target from depth", "depthtrack"),
    "thermal_tiny": TrainableBranch(_thermal_tiny, "thermal", "target from infrared", "lasher"),
}


def find_mask_sequences(root: str | Path, config: SideTrainConfig) -> list[TrackingSequence]:
    """The sequences of ``root`` that have masks, read by the reader of ``config.kind`` with the branch's sensor
    preparation, restricted to ``config.include`` (a ``names:`` split of its shell patterns; empty keeps all)."""
    root = Path(root)
    if not root.is_dir():
        raise MissingFileError(f"dataset root {str(root)!r} is not a directory")
    aux = config.aux_preprocessing
    options = {_SENSOR_OPTION[config.reads]: aux} if aux is not None else {}
    dataset = load_dataset(config.dataset_kind, root, **options)
    if config.include:
        dataset = apply_split(dataset, "names:" + ",".join(config.include))
    sequences = [sequence for sequence in dataset if sequence.mask_paths is not None]
    if not sequences:
        layout = {
            "rgb": "<Sequence>/img/00001.jpg with <Sequence>/mask/00001.png (render some with `fusion-adapter synth`)",
            "depth": "<Sequence>/depth/00000001.png (16-bit millimetres) with <Sequence>/mask/00000001.png (render "
            "some with `fusion-adapter synth --preset rgbd-camo-mini`)",
            "thermal": "<Sequence>/infrared/i000000.png with <Sequence>/mask/000000.png (render some with "
            "`fusion-adapter synth --preset rgbt-mini`)",
        }[config.reads]
        selected = f" matching {list(config.include)}" if config.include else ""
        raise MissingFileError(
            f"no {config.dataset_kind} sequences{selected} with masks under {str(root)!r}: expected {layout}"
        )
    return sequences


def split_sequences(
    sequences: list[TrackingSequence], val_fraction: float, seed: int
) -> tuple[list[TrackingSequence], list[TrackingSequence]]:
    """A seeded split by sequence; at least one sequence on each side."""
    if len(sequences) < 2:
        raise FusionAdapterError("training needs at least two sequences with masks (one is held out for mIoU)")
    if not 0.0 < val_fraction < 1.0:
        raise FusionAdapterError(f"val_fraction must be between 0 and 1, got {val_fraction}")
    order = list(sequences)
    random.Random(seed).shuffle(order)
    count = min(len(order) - 1, max(1, round(len(order) * val_fraction)))
    return order[count:], order[:count]


def _pick(count: int, limit: int | None) -> list[int]:
    """Frame indices of a sequence of ``count`` frames: all, or ``limit`` of them evenly spread."""
    if limit is None or count <= limit:
        return list(range(count))
    return [int(i) for i in np.linspace(0, count - 1, limit).round().astype(int)]


def load_frames(
    sequences: list[TrackingSequence], size: int, frames_per_sequence: int | None, reads: Reads = "rgb"
) -> tuple[torch.Tensor, torch.Tensor, list[dict[str, Any]]]:
    """uint8 inputs (N,C,S,S) and masks (N,1,S,S) in {0,1}, resized to ``size`` (kornia), and which sequence
    and frame each one is. Inputs are the frames' RGB, or for depth and thermal branches their aux channels."""
    images, masks, names = [], [], []
    for sequence in sequences:
        for index in _pick(len(sequence), frames_per_sequence):
            names.append({"sequence": sequence.name, "frames": [index]})
            frame = sequence.frame(index)
            channels = frame[:, :, :3] if reads == "rgb" else frame[:, :, 3:]
            image = kornia.image.image_to_tensor(np.ascontiguousarray(channels), keepdim=False).float()
            target = torch.from_numpy((sequence.mask(index) > 127).astype(np.float32))[None, None]
            resized = kornia.geometry.transform.resize(image, (size, size), antialias=True)
            images.append(resized.round().clamp(0, 255).byte())
            masks.append(kornia.geometry.transform.resize(target, (size, size), interpolation="nearest").byte())
    return torch.cat(images), torch.cat(masks), names


def tracker_normalise(images: torch.Tensor) -> torch.Tensor:
    """uint8 RGB -> float, ImageNet-normalised, as a pytracking tracker feeds its backbone."""
    return IMAGENET(images.float() / 255.0)


def training_input(branch: nn.Module, images: torch.Tensor) -> torch.Tensor:
    """What ``branch`` reads from uint8-valued inputs (0..255): tracker-normalised RGB, or aux x ``AUX_SCALE``."""
    if side_input_of(branch)[0] == "aux":
        return (images.float() * AUX_SCALE).clamp(0.0, 1.0)
    return tracker_normalise(images)


class SegmentationHead(nn.Module):
    """A training-only head: 3x3 conv-BN-ReLU then 1x1 conv to one logit, upsampled to the image size."""

    def __init__(self, in_channels: int, hidden: int = 64) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, hidden, 3, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(hidden)
        self.pred = nn.Conv2d(hidden, 1, 1)

    def forward(self, features: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        logits = self.pred(F.relu(self.bn(self.conv(features))))
        return kornia.geometry.transform.resize(logits, size, interpolation="bilinear", align_corners=False)


def segmentation_loss(logits: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy plus soft Dice (robust to the small object area of many frames)."""
    bce = F.binary_cross_entropy_with_logits(logits, masks)
    probs = logits.sigmoid()
    dice = 1 - (2 * (probs * masks).sum((1, 2, 3)) + 1) / (probs.sum((1, 2, 3)) + masks.sum((1, 2, 3)) + 1)
    return bce + dice.mean()


def mean_iou(confusion: torch.Tensor) -> tuple[float, list[float]]:
    """mIoU and per-class IoU (background, object) from a 2x2 confusion matrix [truth, prediction]."""
    tp = confusion.diag().double()
    union = confusion.sum(0).double() + confusion.sum(1).double() - tp
    ious = [float(t / u) if u > 0 else float("nan") for t, u in zip(tp, union)]
    valid = [i for i in ious if i == i]
    return (sum(valid) / len(valid) if valid else float("nan")), ious


@torch.no_grad()
def evaluate(
    branch: SideBranch, head: SegmentationHead, images: torch.Tensor, masks: torch.Tensor, batch_size: int
) -> tuple[float, list[float]]:
    """Held-out mIoU of branch + head (threshold 0.5 on the object probability)."""
    branch.eval()
    head.eval()
    device = next(head.parameters()).device
    confusion = torch.zeros(2, 2, dtype=torch.long)
    for start in range(0, len(images), batch_size):
        x = training_input(branch, images[start : start + batch_size].to(device))
        truth = masks[start : start + batch_size].to(device).long().flatten()
        pred = (head(branch(x), x.shape[-2:]) > 0).long().flatten()
        confusion += torch.bincount(truth * 2 + pred, minlength=4).view(2, 2).cpu()
    return mean_iou(confusion)


@dataclass(kw_only=True)
class SideTrainConfig(RunSettings):
    """Options of `fusion-adapter train-side` (defaults train trans2seg_tiny in minutes on a CPU).

    ``kind``: the dataset kind the sequences are read as (None: the branch's, :data:`BRANCHES`); ``include``:
    shell patterns of sequence names to train and hold out on (a ``names:`` split; empty: all); ``depth_form``:
    how depth branches get the depth frames ('gray': one channel, 'jet': three), clipped per frame at
    min(3 x median, 10 m) as the readers do by default.
    """

    branch: str = "trans2seg_tiny"
    size: int = 128
    batch_size: int = 8
    val_fraction: float = 0.2
    frames_per_sequence: int | None = 16
    seed: int = 0
    device: str = "auto"
    kind: str | None = None
    include: tuple[str, ...] = ()
    depth_form: Literal["gray", "jet"] = "gray"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.branch not in BRANCHES:
            raise FusionAdapterError(f"train-side trains one of {sorted(BRANCHES)}, got {self.branch!r}")
        if isinstance(self.include, str):
            raise FusionAdapterError("include takes a list of patterns, e.g. ('*camo*',), not one string")
        self.include = tuple(self.include)
        if self.depth_form not in ("gray", "jet"):
            raise FusionAdapterError(f"depth_form must be 'gray' (1 channel) or 'jet' (3), got {self.depth_form!r}")
        if self.size % 16 or self.size < 32:
            raise FusionAdapterError(
                f"size must be a multiple of 16 (the branch's stride), at least 32; got {self.size}"
            )

    @property
    def reads(self) -> Reads:
        """What the branch trains on: 'rgb', 'depth' or 'thermal' frames."""
        return BRANCHES[self.branch].reads

    @property
    def dataset_kind(self) -> str:
        """The dataset kind the sequences are read as: ``kind``, else the branch's."""
        return self.kind or BRANCHES[self.branch].kind

    @property
    def depth_preprocessing(self) -> DepthPreprocessing:
        """How depth frames become the branch's aux channels (the readers' default clip, ``depth_form``)."""
        return DepthPreprocessing(form=self.depth_form)

    @property
    def aux_preprocessing(self) -> DepthPreprocessing | ThermalPreprocessing | None:
        """How the branch's second-sensor frames are prepared (None for an RGB branch): depth as above, infrared
        as the RGB-T readers prepare it by default (one grey channel)."""
        return {"rgb": None, "depth": self.depth_preprocessing, "thermal": ThermalPreprocessing()}[self.reads]

    def command(self, root: str | Path, out: str | Path) -> str:
        """The `fusion-adapter train-side` command line that runs these options."""
        words = ["fusion-adapter", "train-side", "--data", str(root), "--out", str(out), "--branch", self.branch]
        for option, value in (
            ("size", self.size), ("epochs", self.epochs), ("batch-size", self.batch_size), ("lr", self.lr),
            ("weight-decay", self.weight_decay), ("val-fraction", self.val_fraction),
            ("frames-per-sequence", self.frames_per_sequence or 0), ("seed", self.seed),
        ):
            words += [f"--{option}", str(value)]
        if self.kind is not None:
            words += ["--kind", self.kind]
        for pattern in self.include:
            words += ["--include", pattern]
        if self.reads == "depth":
            words += ["--depth-form", self.depth_form]
        return shlex.join(words)


@dataclass
class SideTrainResult(RunResult):
    """The run's result plus the held-out mIoU (and per-class IoU), data sizes, the loss per epoch and where the
    weights went."""

    miou: float = float("nan")
    iou: list[float] = field(default_factory=list)
    train_frames: int = 0
    val_frames: int = 0
    train_sequences: list[str] = field(default_factory=list)
    val_sequences: list[str] = field(default_factory=list)
    epoch_losses: list[float] = field(default_factory=list)
    seconds: float = 0.0
    weights: Path | None = None

    def to_dict(self) -> dict:
        """A JSON-ready dict (printed by --json and stored in the weights' metadata)."""
        data = {k: v for k, v in asdict(self).items() if k != "history"}
        data["out_dir"] = str(self.out_dir)
        data["weights"] = None if self.weights is None else str(self.weights)
        return data


class SideTrainingJob(Job):
    """A side branch and its training-only segmentation head on in-memory frames (a :class:`Job` of the loop)."""

    nan_hint = "lower --lr, then rerun with --resume"

    def __init__(
        self,
        config: SideTrainConfig,
        frames: tuple[torch.Tensor, torch.Tensor, list[dict[str, Any]]],
        sequences: dict[str, list[str]],
        device: torch.device,
    ) -> None:
        self.name = f"train-side {config.branch}"
        self.config = config
        self.images, self.masks, self.meta = frames
        self.sequences = sequences
        self.device = device
        torch.manual_seed(config.seed)
        self.branch = BRANCHES[config.branch].build(config).to(device)
        self.head = SegmentationHead(self.branch.feature_info[0].channels).to(device)
        parameters = [*self.branch.parameters(), *self.head.parameters()]
        optimizer = torch.optim.AdamW(parameters, lr=config.lr, weight_decay=config.weight_decay)
        self.steps_per_epoch = max(1, len(self.images) // config.batch_size)
        schedule = Schedule("one-cycle", peak_fraction=0.1)
        scheduler = schedule.build(optimizer, config.epochs, self.steps_per_epoch)
        self._optimization = Optimization("adamw", optimizer, parameters, scheduler, schedule.interval)
        # colour jitter is for RGB only: depth values are distances, not colours
        jitter = [K.ColorJitter(0.2, 0.2, 0.2, 0.02, p=0.5)] if config.reads == "rgb" else []
        self.augment = K.AugmentationSequential(
            K.RandomHorizontalFlip(),
            K.RandomResizedCrop((config.size, config.size), scale=(0.5, 1.0)),
            *jitter,
            data_keys=["input", "mask"],
        )
        self.generator = torch.Generator().manual_seed(config.seed)
        self._epoch_start = self.generator.get_state()
        self._in_epoch = False
        self._order = torch.arange(len(self.images))

    @property
    def num_epochs(self) -> int:
        return self.config.epochs

    def settings(self) -> dict[str, Any]:
        config = {k: v for k, v in asdict(self.config).items() if k != "device"}
        return {"config": config, "sequences": self.sequences}

    def state_tensors(self) -> dict[str, torch.Tensor]:
        state = {f"branch.{k}": v for k, v in self.branch.state_dict().items()}
        state.update({f"seg_head.{k}": v for k, v in self.head.state_dict().items()})
        # the order generator as the next begin_epoch needs it: before this epoch's draw while inside one
        state["order_generator"] = self._epoch_start if self._in_epoch else self.generator.get_state()
        return state

    def load_state_tensors(self, tensors: Mapping[str, torch.Tensor]) -> None:
        self.branch.load_state_dict({k[7:]: v for k, v in tensors.items() if k.startswith("branch.")})
        self.head.load_state_dict({k[9:]: v for k, v in tensors.items() if k.startswith("seg_head.")})
        self.generator.set_state(tensors["order_generator"])

    def optimization(self, epoch: int) -> Optimization:
        return self._optimization

    def begin_epoch(self, epoch: int) -> None:
        self.branch.train()
        self.head.train()
        self._epoch_start = self.generator.get_state()
        self._order = torch.randperm(len(self.images), generator=self.generator)
        self._in_epoch = True

    def num_batches(self, epoch: int) -> int:
        return self.steps_per_epoch

    def batch_size(self, epoch: int) -> int:
        return self.config.batch_size

    def batches(self, epoch: int, start: int) -> Iterable[torch.Tensor]:
        size = self.config.batch_size
        for step in range(start, self.steps_per_epoch):
            yield self._order[step * size : (step + 1) * size]
        self._in_epoch = False

    def batch_meta(self, batch: torch.Tensor) -> list[dict[str, Any]]:
        return [self.meta[int(i)] for i in batch]

    def losses(self, batch: torch.Tensor) -> dict[str, torch.Tensor]:
        inputs = self.images[batch].to(self.device).float() / 255.0
        mask = self.masks[batch].to(self.device).float()
        inputs, mask = self.augment(inputs, mask)
        x = training_input(self.branch, (inputs * 255.0).clamp(0, 255))
        return {"total": segmentation_loss(self.head(self.branch(x), x.shape[-2:]), (mask > 0.5).float())}


def train_side(
    root: str | Path,
    out_dir: str | Path,
    config: SideTrainConfig | None = None,
    *,
    resume: bool = False,
    restart: bool = False,
    progress: bool = True,
) -> SideTrainResult:
    """Train the branch with a segmentation head on ``root``'s masks, in the run folder ``out_dir``.

    RGB branches read the sequences' images, depth and thermal branches their depth or infrared frames
    (:data:`BRANCHES`). The folder holds what every run writes (checkpoints/, train.log, metrics.jsonl) and the
    product, ``<branch>.safetensors`` (branch and ``seg_head.*``). A folder that holds a run is refused unless
    ``resume`` (continue it exactly) or ``restart`` (start it over).
    """
    config = config or SideTrainConfig()
    out_dir = Path(out_dir)
    if out_dir.suffix == ".safetensors":
        raise FusionAdapterError(
            f"train-side writes into a run folder: give --out {out_dir.with_suffix('')} (the weights go to "
            f"{out_dir.with_suffix('') / f'{config.branch}.safetensors'}), not the weights file"
        )
    if out_dir.is_file():
        raise FusionAdapterError(f"--out {out_dir} is a file; give the run folder to write into")
    started = time.perf_counter()
    auto = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(auto if config.device == "auto" else config.device)
    sequences_found = find_mask_sequences(root, config)
    train_seqs, val_seqs = split_sequences(sequences_found, config.val_fraction, config.seed)
    aux = config.aux_preprocessing
    train_frames = load_frames(train_seqs, config.size, config.frames_per_sequence, config.reads)
    val_images, val_masks, _ = load_frames(val_seqs, config.size, config.frames_per_sequence, config.reads)
    logger.info(
        "train-side: %d frames of %d sequences; held out %d of %d",
        len(train_frames[0]),
        len(train_seqs),
        len(val_images),
        len(val_seqs),
    )
    sequences = {"train": [s.name for s in train_seqs], "val": [s.name for s in val_seqs]}
    job = SideTrainingJob(config, train_frames, sequences, device)
    run = TrainingLoop(job, out_dir, device=device, progress=progress).run(resume=resume, restart=restart)
    miou, ious = evaluate(job.branch, job.head, val_images, val_masks, config.batch_size)
    target = BRANCHES[config.branch].target
    logger.info("held-out mIoU %.4f (background %.4f, %s %.4f)", miou, ious[0], target, ious[1])
    result = SideTrainResult(
        out_dir,
        len(run.history),
        run.step,
        run.history[-1]["losses"] if run.history else {},
        run.history,
        miou=miou,
        iou=ious,
        train_frames=len(train_frames[0]),
        val_frames=len(val_images),
        train_sequences=sequences["train"],
        val_sequences=sequences["val"],
        epoch_losses=[entry["losses"]["loss"] for entry in run.history],
    )
    job.branch.freeze()
    head_state = {f"seg_head.{k}": v for k, v in job.head.state_dict().items()}
    result.seconds = time.perf_counter() - started
    extra_meta = {f"{aux.modality}_preprocessing": aux.to_dict()} if aux is not None else {}
    result.weights = job.branch.to("cpu").save(
        out_dir / f"{config.branch}.safetensors",
        extra=head_state,
        branch=config.branch,
        train_config=asdict(config),
        result=result.to_dict(),
        command=config.command(root, out_dir),
        **extra_meta,
    )
    return result
