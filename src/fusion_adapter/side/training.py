"""Train a side branch to segment the target (transparent, camouflaged, or seen in depth) on per-frame masks.

The data are sequence folders with masks, as the synthetic benchmarks write them: TOTB-style
``<root>/<Class>/<Class>_<N>/img/00001.jpg`` with ``mask/00001.png`` (uint8, 0 background, 255 object;
the class level may be absent), DepthTrack-style ``<root>/<seq>/color/00000001.jpg`` with
``depth/00000001.png`` (16-bit millimetres) and ``mask/00000001.png``, or LasHeR-style
``<root>/<seq>/visible/v000000.jpg`` with ``infrared/i000000.png`` and ``mask/000000.png`` (masks pair with
frames by the number that ends their names). :data:`BRANCHES` says what each trainable branch is built from
and reads: RGB branches get the frames in the tracker's normalisation, depth and thermal branches the depth or
infrared frames prepared as the readers prepare them (:class:`~fusion_adapter.data.multimodal.
DepthPreprocessing`, :class:`~fusion_adapter.data.multimodal.ThermalPreprocessing`; infrared registered by the
sequence's ``infrared_offset.txt``), as uint8 x ``AUX_SCALE``, and learn the object mask from that sensor alone.
Sequences, not frames, are split into training and held-out sets, so the reported mIoU (mean over
background and object of the IoU accumulated over the held-out frames) measures frames of unseen
sequences. A small segmentation head on the branch's features exists only for training; it is saved
under ``seg_head.*`` and ignored when the branch loads.
"""

from __future__ import annotations

import fnmatch
import logging
import random
import re
import shlex
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import kornia
import kornia.augmentation as K
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..binding import IMAGENET
from ..data.multimodal import DepthPreprocessing, ThermalPreprocessing, read_infrared_offset
from ..errors import FusionAdapterError, MissingFileError
from ..train.loop import Job, Optimization, TrainingLoop
from ..train.run import RunResult, RunSettings, Schedule
from .base import AUX_SCALE, SideBranch, side_input_of
from .depth import TINY as DEPTH_TINY
from .depth import DepthResNetBranch
from .thermal import ThermalResNetBranch
from .trans2seg import MEDIUM, TINY, Trans2SegBranch

logger = logging.getLogger("fusion_adapter.train")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
Reads = Literal["rgb", "depth", "thermal"]
#: The frame folders each kind of input is read from, and the suffixes of its files.
_INPUTS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "rgb": (("img", "color", "visible"), IMAGE_SUFFIXES),
    "depth": (("depth",), (".png",)),
    "thermal": (("infrared",), IMAGE_SUFFIXES + (".tif", ".tiff")),
}
_FRAME_NUMBER = re.compile(r"(\d+)$")


@dataclass(frozen=True)
class TrainableBranch:
    """A branch train-side trains: its factory (given the run's options, returns it unfrozen), what it reads
    (``"rgb"``, ``"depth"`` or ``"thermal"`` frames) and what its masks show (for the log)."""

    build: Callable[[SideTrainConfig], SideBranch]
    reads: Reads
    target: str


def _depth_tiny(config: SideTrainConfig) -> SideBranch:
    return DepthResNetBranch(DEPTH_TINY, aux_channels=config.depth_preprocessing.channels, frozen=False)


def _thermal_tiny(config: SideTrainConfig) -> SideBranch:
    return ThermalResNetBranch(DEPTH_TINY, aux_channels=1, frozen=False)


#: The branches `fusion-adapter train-side --branch NAME` trains.
BRANCHES: dict[str, TrainableBranch] = {
    "trans2seg_tiny": TrainableBranch(lambda c: Trans2SegBranch(TINY, frozen=False), "rgb", "transparent object"),
    "trans2seg": TrainableBranch(lambda c: Trans2SegBranch(MEDIUM, frozen=False), "rgb", "transparent object"),
    "camouflage_tiny": TrainableBranch(lambda c: Trans2SegBranch(TINY, frozen=False), "rgb", "camouflaged target"),
    "depth_tiny": TrainableBranch(_depth_tiny, "depth", "target from depth"),
    "thermal_tiny": TrainableBranch(_thermal_tiny, "thermal", "target from infrared"),
}


@dataclass(frozen=True)
class MaskedSequence:
    """One sequence folder's frames that have a mask, as (input path, mask path) pairs in frame order; the
    input is the RGB image, or the depth or infrared frame for a depth or thermal branch."""

    name: str
    frames: tuple[tuple[Path, Path], ...]


def find_mask_sequences(
    root: str | Path, reads: Reads = "rgb", include: Sequence[str] = ()
) -> list[MaskedSequence]:
    """Every folder under ``root`` with ``img/`` (or ``color/``, ``visible/``) and ``mask/`` subfolders, sorted by
    path; for ``reads="depth"`` the folders with ``depth/`` and ``mask/``, for ``"thermal"`` those with
    ``infrared/`` and ``mask/``. Masks pair with frames by the number that ends their names. ``include``: shell
    patterns (fnmatch) of the sequence names (paths relative to ``root``) to keep; empty keeps all."""
    root = Path(root)
    if not root.is_dir():
        raise MissingFileError(f"dataset root {str(root)!r} is not a directory")
    if reads not in _INPUTS:
        raise FusionAdapterError(f"reads must be one of {', '.join(map(repr, _INPUTS))}, got {reads!r}")
    inputs, suffixes = _INPUTS[reads]
    sequences = []
    for mask_dir in sorted(root.rglob("mask")):
        if not mask_dir.is_dir():
            continue
        input_dir = next((mask_dir.parent / n for n in inputs if (mask_dir.parent / n).is_dir()), None)
        name = str(mask_dir.parent.relative_to(root))
        if input_dir is None or (include and not any(fnmatch.fnmatchcase(name, p) for p in include)):
            continue
        masks = {_number(p): p for p in mask_dir.iterdir() if p.suffix.lower() == ".png"}
        frames = tuple(
            (path, masks[_number(path)])
            for path in sorted(input_dir.iterdir())
            if path.suffix.lower() in suffixes and _number(path) in masks
        )
        if frames:
            sequences.append(MaskedSequence(name, frames))
    if not sequences:
        layout = {
            "rgb": "<Sequence>/img/00001.jpg with <Sequence>/mask/00001.png (render some with `fusion-adapter synth`)",
            "depth": "<Sequence>/depth/00000001.png (16-bit millimetres) with <Sequence>/mask/00000001.png (render "
            "some with `fusion-adapter synth --preset rgbd-camo-mini`)",
            "thermal": "<Sequence>/infrared/i000000.png with <Sequence>/mask/000000.png (render some with "
            "`fusion-adapter synth --preset rgbt-mini`)",
        }[reads]
        selected = f" matching {list(include)}" if include else ""
        raise MissingFileError(f"no sequences{selected} with masks under {str(root)!r}: expected {layout}")
    return sequences


def _number(path: Path) -> int | None:
    """The frame number that ends a file's name (``00001``, ``v000000``, ``i000000``), None without one."""
    match = _FRAME_NUMBER.search(path.stem)
    return int(match.group(1)) if match else None


def split_sequences(
    sequences: list[MaskedSequence], val_fraction: float, seed: int
) -> tuple[list[MaskedSequence], list[MaskedSequence]]:
    """A seeded split by sequence; at least one sequence on each side."""
    if len(sequences) < 2:
        raise FusionAdapterError("training needs at least two sequences with masks (one is held out for mIoU)")
    if not 0.0 < val_fraction < 1.0:
        raise FusionAdapterError(f"val_fraction must be between 0 and 1, got {val_fraction}")
    order = list(sequences)
    random.Random(seed).shuffle(order)
    count = min(len(order) - 1, max(1, round(len(order) * val_fraction)))
    return order[count:], order[:count]


def _pick(frames: tuple[tuple[Path, Path], ...], limit: int | None) -> list[tuple[Path, Path]]:
    if limit is None or len(frames) <= limit:
        return list(frames)
    positions = np.linspace(0, len(frames) - 1, limit).round().astype(int)
    return [frames[i] for i in positions]


def _read_input(path: Path, aux: DepthPreprocessing | ThermalPreprocessing | None) -> torch.Tensor | None:
    """(1,C,H,W) float 0..255: the RGB image, or the depth (16-bit mm) or infrared frame prepared as the readers
    prepare it (infrared registered by its sequence's ``infrared_offset.txt``)."""
    if aux is not None:
        offset = read_infrared_offset(path.parent.parent) if isinstance(aux, ThermalPreprocessing) else None
        return kornia.image.image_to_tensor(aux.read_file(path, f"frame {path.stem}", offset), keepdim=False).float()
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        return None
    return kornia.color.bgr_to_rgb(kornia.image.image_to_tensor(bgr, keepdim=False).float())


def load_frames(
    sequences: list[MaskedSequence],
    size: int,
    frames_per_sequence: int | None,
    aux: DepthPreprocessing | ThermalPreprocessing | None = None,
) -> tuple[torch.Tensor, torch.Tensor, list[dict[str, Any]]]:
    """uint8 inputs (N,C,S,S) and masks (N,1,S,S) in {0,1}, resized to ``size`` (kornia), and which sequence
    and frame each one is. Inputs are RGB, or with ``aux`` the sequences' depth or infrared frames so prepared."""
    images, masks, names = [], [], []
    for sequence in sequences:
        for image_path, mask_path in _pick(sequence.frames, frames_per_sequence):
            names.append({"sequence": sequence.name, "frames": [image_path.stem]})
            image = _read_input(image_path, aux)
            mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
            if image is None or mask is None:
                raise OSError(f"cannot decode {image_path if image is None else mask_path}")
            target = torch.from_numpy((mask > 127).astype(np.float32))[None, None]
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

    ``include``: shell patterns of sequence names to train and hold out on (empty: all); ``depth_form``:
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
    sequences_found = find_mask_sequences(root, config.reads, config.include)
    train_seqs, val_seqs = split_sequences(sequences_found, config.val_fraction, config.seed)
    aux = config.aux_preprocessing
    train_frames = load_frames(train_seqs, config.size, config.frames_per_sequence, aux)
    val_images, val_masks, _ = load_frames(val_seqs, config.size, config.frames_per_sequence, aux)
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
