"""Pretrain a whole ToMP network (backbone and head, not an adapter) with its own training objective.

This is how the bundled ``tomp_tiny`` weights are made: the network trains from scratch on tracking
sequences (the synthetic benchmark's opaque classes stand in for LaSOT / GOT-10k) with the binding's
objective (GIoU + LBHinge on 2 train + 1 test frame crops), AdamW with linear warm-up and cosine decay.

    result = pretrain([dataset], "runs/tomp_tiny", PretrainConfig(epochs=10, seed=0))
    net = fa.trackers.create("tomp_tiny", checkpoint=result.weights)

Runs are deterministic on CPU: samples are pure functions of ``(seed, epoch, index)``, the network is
initialised from ``seed`` and the dropout generator is reseeded at every epoch, so a run resumed from
its per-epoch checkpoint ends with the same weights as one that never stopped. The out folder holds
``checkpoint.safetensors`` (weights, AdamW state and progress, replaced atomically after each epoch)
and, when done, ``<tracker>.safetensors`` (weights only) with the ``<tracker>.json`` sidecar.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import hashlib
import json
import math
import os
import platform
import time
from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save
from torch import nn
from tqdm import tqdm

from ..data.dataset import Dataset
from ..data.processing import Augmentation, TripletDataset, make_loader
from ..data.sampling import TripletSampler
from ..data.synthetic.presets import PRESETS
from ..errors import FusionAdapterError
from ..fileio import atomic_write_bytes, atomic_write_text
from ..state_dict import load_state_dict_strict

CHECKPOINT = "checkpoint.safetensors"
CHECKPOINT_FORMAT = "fusion-adapter/tomp-pretrain-checkpoint/1"

#: The synthetic training set of the bundled weights: opaque classes only, rendered under their own
#: preset name so that no sequence coincides with the ``totb-mini`` sequences they are evaluated on.
PRETRAIN_PRESET = PRESETS["tomp-pretrain"]

# Fields that may change between a run and its resumption (they do not alter the result on one thread).
_RESUMABLE_CHANGES = frozenset({"num_workers", "threads"})


class PretrainError(FusionAdapterError):
    """A pretraining run that cannot start or resume (bad settings, mismatched checkpoint, diverged loss)."""


@dataclass
class PretrainConfig:
    """Settings of one pretraining run; everything that decides its result is here and in the data.

    ``giou_smooth`` replaces the objective's GIoU smoothing: ToMP's 1.0 is tiny next to box areas in
    crop units (about 0.04), which makes shrinking every box to nothing a near-minimum of the loss when
    the regressor starts from scratch; the plain GIoU (0.0) has no such basin. ``dropout`` overrides
    the network's transformer dropout while training (None keeps it): at 0.1 the small head's training
    scores were dominated by dropout noise that inference never sees, so the score maps the tracker
    thresholds stayed near zero; dropout is not part of the weights, which load into the stock network.
    """

    tracker: str = "tomp_tiny"
    epochs: int = 10
    samples_per_epoch: int = 3200
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    final_lr_fraction: float = 0.02
    max_gap: int = 200
    giou_smooth: float = 0.0
    dropout: float | None = 0.0
    seed: int = 0
    augmentation: dict[str, Any] = field(default_factory=lambda: dataclasses.asdict(Augmentation()))
    num_workers: int = 0
    threads: int | None = None

    def __post_init__(self) -> None:
        for name in ("epochs", "samples_per_epoch", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise PretrainError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.samples_per_epoch < self.batch_size:
            raise PretrainError(
                f"samples_per_epoch ({self.samples_per_epoch}) is smaller than one batch ({self.batch_size}); raise it"
            )
        if not self.lr > 0 or self.weight_decay < 0 or self.warmup_steps < 0:
            raise PretrainError("lr must be > 0, weight_decay and warmup_steps >= 0")
        if self.dropout is not None and not 0.0 <= self.dropout < 1.0:
            raise PretrainError(f"dropout must be in [0, 1) (or None to keep the network's), got {self.dropout}")
        if not 0.0 <= self.final_lr_fraction <= 1.0:
            raise PretrainError(f"final_lr_fraction must be in [0, 1], got {self.final_lr_fraction}")
        if self.threads is not None and self.threads < 1:
            raise PretrainError(f"threads must be >= 1 (or None for torch's default), got {self.threads}")
        Augmentation(**self.augmentation)

    @property
    def steps_per_epoch(self) -> int:
        """Optimiser steps per epoch (an incomplete last batch is dropped)."""
        return self.samples_per_epoch // self.batch_size

    @property
    def total_steps(self) -> int:
        """Optimiser steps of the whole run (the cosine schedule spans them)."""
        return self.steps_per_epoch * self.epochs

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready fields, as the checkpoint and the sidecar record them."""
        return dataclasses.asdict(self)


@dataclass
class PretrainResult:
    """Where a finished run left its files, and what it recorded."""

    out_dir: Path
    weights: Path
    sidecar: Path
    info: dict[str, Any]
    complete: bool = True


def learning_rate(step: int, config: PretrainConfig) -> float:
    """The learning rate of optimiser step ``step`` (0-based): linear warm-up, then cosine decay."""
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    span = max(1, config.total_steps - config.warmup_steps)
    progress = min(1.0, (step - config.warmup_steps) / span)
    floor = config.final_lr_fraction
    return config.lr * (floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress)))


def select_classes(dataset: Dataset, patterns: SequenceABC[str], name: str | None = None) -> Dataset:
    """The sequences of ``dataset`` whose class matches one of the glob ``patterns`` (e.g. 'Opaque*')."""
    kept = dataset.filter(lambda s: any(fnmatch.fnmatchcase(s.class_name or "", p) for p in patterns), name=name)
    if not len(kept):
        raise PretrainError(
            f"no sequence of {dataset.name} (classes {dataset.classes}) matches {list(patterns)}; "
            "check the dataset root and the --classes patterns"
        )
    return kept


def describe_data(datasets: SequenceABC[Dataset]) -> list[dict[str, Any]]:
    """What a run trained on: per dataset its name, root, size and a digest of its sequence names and lengths."""
    out = []
    for dataset in datasets:
        digest = hashlib.sha256()
        for sequence in dataset:
            digest.update(f"{sequence.name}:{len(sequence)};".encode())
        out.append(
            {
                "name": dataset.name,
                "root": None if dataset.root is None else str(dataset.root),
                "sequences": len(dataset),
                "frames": sum(len(s) for s in dataset),
                "classes": dataset.classes,
                "sequences_sha256": digest.hexdigest(),
            }
        )
    return out


def _weights_state(net: nn.Module) -> dict[str, torch.Tensor]:
    """The state dict with each shared tensor once (safetensors refuses aliases; loaders restore them)."""
    seen: set[tuple[int, int, tuple[int, ...]]] = set()
    state = {}
    for key, tensor in net.state_dict().items():
        view = (tensor.untyped_storage().data_ptr(), tensor.storage_offset(), tuple(tensor.shape))
        if tensor.numel() and view in seen:
            continue
        seen.add(view)
        state[key] = tensor.detach().contiguous().clone()
    return state


def _load_weights(net: nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Load ``state`` strictly, restoring the keys of tensors the network shares."""
    load_state_dict_strict(net, state, source, hint="Was it written for another tracker or configuration?")


def _atomic_save(tensors: dict[str, torch.Tensor], path: Path, metadata: dict[str, str]) -> None:
    """Write a safetensors file atomically (a reader sees the old file or the whole new one)."""
    atomic_write_bytes(path, save(tensors, metadata=metadata))


def _atomic_json(data: dict[str, Any], path: Path) -> None:
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")


def save_checkpoint(path: Path, net: nn.Module, optimizer: torch.optim.Optimizer, progress: dict[str, Any]) -> None:
    """Write weights, AdamW state and ``progress`` (epoch, step, config, history) to one safetensors file."""
    tensors = {f"model.{k}": v for k, v in _weights_state(net).items()}
    optim_state = optimizer.state_dict()
    for index, entries in optim_state["state"].items():
        for name, value in entries.items():
            if not isinstance(value, torch.Tensor):
                raise PretrainError(f"optimizer state {name!r} is not a tensor; only tensor state can be saved")
            tensors[f"optim.{index}.{name}"] = value.detach().contiguous().clone()
    metadata = {
        "format": CHECKPOINT_FORMAT,
        "progress": json.dumps(progress),
        "param_groups": json.dumps(optim_state["param_groups"]),
    }
    _atomic_save(tensors, path, metadata)


def load_checkpoint(path: Path, net: nn.Module, optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """Restore a :func:`save_checkpoint` file into ``net`` and ``optimizer``; return its progress record."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata() or {}
    if metadata.get("format") != CHECKPOINT_FORMAT:
        raise PretrainError(
            f"{path} is not a pretraining checkpoint (format {metadata.get('format')!r}); "
            "choose another out folder or delete the file"
        )
    tensors = load_file(str(path))
    model = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    _load_weights(net, model, f"checkpoint {path}")
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": json.loads(metadata["param_groups"])})
    return json.loads(metadata["progress"])


def _epoch_seed(seed: int, epoch: int) -> int:
    """The torch seed of an epoch (drives dropout), so that resuming at an epoch boundary changes nothing."""
    return int.from_bytes(hashlib.sha256(f"tomp-pretrain/{seed}/{epoch}".encode()).digest()[:7], "little")


def _check_resumable(saved: dict[str, Any], config: PretrainConfig, data: list[dict[str, Any]], path: Path) -> None:
    before = {k: v for k, v in saved["config"].items() if k not in _RESUMABLE_CHANGES}
    now = {k: v for k, v in json.loads(json.dumps(config.to_dict())).items() if k not in _RESUMABLE_CHANGES}
    changed = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
    if changed:
        detail = ", ".join(f"{k}: {before.get(k)!r} -> {now.get(k)!r}" for k in changed)
        raise PretrainError(
            f"{path} was written by a run with other settings ({detail}); resume with the same settings, "
            "or use another out folder (or resume=False to start over)"
        )
    if saved["data"] != data:
        raise PretrainError(
            f"{path} was trained on other data ({saved['data']}); resume on the same sequences, "
            "or use another out folder"
        )


def pretrain(
    datasets: SequenceABC[Dataset],
    out_dir: str | os.PathLike[str],
    config: PretrainConfig | None = None,
    *,
    resume: bool = True,
    progress: bool = True,
    stop_after: int | None = None,
) -> PretrainResult:
    """Train ``config.tracker``'s whole network on ``datasets`` and write its weights into ``out_dir``.

    Resumes from ``out_dir/checkpoint.safetensors`` when present (and ``resume``); a complete run there
    is only re-exported. ``stop_after`` ends this call after that many epochs (``complete`` is then
    False and only the checkpoint is written; call again to go on). Datasets need distinct names.
    """
    from .. import __version__
    from ..registry import resolve_binding

    config = config or PretrainConfig()
    names = [d.name for d in datasets]
    if len(set(names)) != len(names):
        raise PretrainError(f"datasets must have distinct names, got {names}; rename them (Dataset.filter(name=...))")
    binding = resolve_binding(config.tracker)
    objective = dataclasses.replace(binding.objective, giou_smooth=config.giou_smooth)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    weights_path, sidecar_path = out / f"{config.tracker}.safetensors", out / f"{config.tracker}.json"
    checkpoint_path = out / CHECKPOINT
    previous_threads = torch.get_num_threads()
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    try:
        data = describe_data(datasets)
        sampler = TripletSampler(
            datasets,
            num_train_frames=objective.num_train_frames,
            num_test_frames=objective.num_test_frames,
            max_gap=config.max_gap,
            samples_per_epoch=config.samples_per_epoch,
            seed=config.seed,
        )
        triplets = TripletDataset(sampler, binding.crop, binding.normalization, Augmentation(**config.augmentation))
        torch.manual_seed(config.seed)
        net = binding.build_network() if config.dropout is None else binding.build_network(dropout=config.dropout)
        optimizer = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        record: dict[str, Any] = {"epoch": 0, "step": 0, "elapsed_s": 0.0, "history": []}
        if resume and checkpoint_path.is_file():
            saved = load_checkpoint(checkpoint_path, net, optimizer)
            _check_resumable(saved, config, data, checkpoint_path)
            record = {k: saved[k] for k in record}
        elif checkpoint_path.is_file():
            checkpoint_path.unlink()
        if stop_after is not None and stop_after < 1:
            raise PretrainError(f"stop_after must be >= 1 (or None), got {stop_after}")
        last_epoch = config.epochs if stop_after is None else min(config.epochs, record["epoch"] + stop_after)
        net.train()
        for epoch in range(record["epoch"], last_epoch):
            started = time.perf_counter()
            torch.manual_seed(_epoch_seed(config.seed, epoch))
            sampler.set_epoch(epoch)
            loader = make_loader(triplets, config.batch_size, epoch, num_workers=config.num_workers)
            totals: dict[str, float] = {}
            bar = tqdm(
                loader,
                desc=f"pretrain {config.tracker} epoch {epoch + 1}/{config.epochs}",
                unit="batch",
                disable=not progress,
            )
            for count, batch in enumerate(bar, start=1):
                lr = learning_rate(record["step"], config)
                for group in optimizer.param_groups:
                    group["lr"] = lr
                losses = objective.loss(net, batch)
                loss = losses['total']
                stats = {'loss': float(loss.detach()), **{k: float(v) for k, v in losses.items() if k != 'total'}}
                if not math.isfinite(stats["loss"]):
                    raise PretrainError(
                        f"loss became {stats['loss']} at step {record['step']} (epoch {epoch}, samples "
                        f"{[m['sequence'] for m in batch['meta']][:4]}...); lower --lr or raise --warmup-steps"
                    )
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                record["step"] += 1
                for key, value in stats.items():
                    totals[key] = totals.get(key, 0.0) + value
                bar.set_postfix(loss=f"{totals['loss'] / count:.3f}", lr=f"{lr:.2e}")
            bar.close()
            seconds = time.perf_counter() - started
            record["elapsed_s"] += seconds
            record["epoch"] = epoch + 1
            record["history"].append(
                {"epoch": epoch + 1, "seconds": round(seconds, 2), **{k: v / count for k, v in totals.items()}}
            )
            save_checkpoint(checkpoint_path, net, optimizer, {**record, "config": config.to_dict(), "data": data})
        net.eval()
        if record["epoch"] < config.epochs:
            partial = {**record, "config": config.to_dict(), "data": data}
            return PretrainResult(out, weights_path, sidecar_path, partial, complete=False)
        info = {
            "tracker": config.tracker,
            "network_config": dataclasses.asdict(net.config) if hasattr(net, "config") else None,
            "pretrain_config": config.to_dict(),
            "data": data,
            "epochs": record["epoch"],
            "steps": record["step"],
            "wall_seconds": round(record["elapsed_s"], 1),
            "history": record["history"],
            "library_version": __version__,
            "torch_version": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "platform": platform.platform(),
        }
        _atomic_save(_weights_state(net), weights_path, {"format": "pt", "tracker": config.tracker})
        info["weights_sha256"] = hashlib.sha256(weights_path.read_bytes()).hexdigest()
        _atomic_json(info, sidecar_path)
        return PretrainResult(out, weights_path, sidecar_path, info)
    finally:
        torch.set_num_threads(previous_threads)
