"""Pretrain a whole tracker network (backbone and head, not an adapter) with its binding's objective.

Any registered binding with an objective can be pretrained: the network trains from scratch on
tracking sequences (the synthetic benchmark's opaque classes stand in for LaSOT / GOT-10k) with the
objective on crops its binding describes, AdamW with linear warm-up and cosine decay. This is how
the bundled tiny trackers are made (docs/results.md gives each command).

    result = pretrain([dataset], "runs/tomp_tiny", PretrainConfig(tracker="tomp_tiny", epochs=10))
    net = fa.trackers.create("tomp_tiny", checkpoint=result.weights)

``objective_options`` replace fields of the binding's objective (a dataclass), ``network_options``
go to its network builder (e.g. ``{"dropout": 0.0}`` for ToMP). ``init_weights`` starts the network
from the tensors of a weights file that fit it (another tracker's backbone, as pytracking starts from
ImageNet ones) and ``freeze`` keeps modules as they are (eval mode, no gradients), as ATOM trains its
IoU-Net on a fixed backbone. Runs are deterministic on CPU:
samples are pure functions of ``(seed, epoch, index)``, the network is initialised from ``seed`` and
the dropout generator is reseeded at every epoch; the shared training loop (``train/loop.py``)
checkpoints after every epoch (and on Ctrl-C), so a resumed run ends with the same weights as one
that never stopped. When done, the out folder holds ``<tracker>.safetensors`` (weights only) and the
``<tracker>.json`` sidecar.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import hashlib
import json
import os
import platform
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save
from torch import nn

from ..binding import Objective, TrackerBinding
from ..data.dataset import Dataset
from ..data.processing import Augmentation, TripletDataset, make_loader
from ..data.sampling import TripletSampler
from ..data.synthetic.presets import PRESETS
from ..errors import FusionAdapterError
from ..fileio import atomic_write_bytes, atomic_write_text
from ..registry import resolve_binding
from ..spec import resolve_submodule
from ..state_dict import load_matching, load_state_dict_strict, read_safetensors, unique_state_dict
from .loop import Job, Optimization, Progress, TrainingLoop
from .run import RunResult, RunSettings, Schedule

#: The synthetic training set of the bundled tiny trackers: opaque classes only, rendered under their
#: own preset name so that no sequence coincides with the ``totb-mini`` sequences they are evaluated on.
PRETRAIN_PRESET = PRESETS["tomp-pretrain"]

# Fields that may change between a run and its resumption (they do not alter the result on one thread).
_RESUMABLE_CHANGES = frozenset({"num_workers", "threads"})


class PretrainError(FusionAdapterError):
    """A pretraining run that cannot start or resume (bad settings, mismatched checkpoint, diverged loss)."""


@dataclass(kw_only=True)
class PretrainConfig(RunSettings):
    """Settings of one pretraining run; everything that decides its result is here and in the data.

    ``tracker`` names the registered binding whose network trains (it needs an objective). The learning rate
    warms up linearly over ``warmup_steps`` steps, then decays on a cosine to ``final_lr_fraction`` of ``lr``.
    """

    tracker: str = field(kw_only=False)
    samples_per_epoch: int = 3200
    warmup_steps: int = 100
    final_lr_fraction: float = 0.02
    max_gap: int = 200
    seed: int = 0
    augmentation: dict[str, Any] = field(default_factory=lambda: dataclasses.asdict(Augmentation()))
    objective_options: dict[str, Any] = field(default_factory=dict)
    network_options: dict[str, Any] = field(default_factory=dict)
    init_weights: str | None = None
    freeze: list[str] = field(default_factory=list)
    num_workers: int = 0
    threads: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if int(self.samples_per_epoch) < 1:
            raise PretrainError(f"samples_per_epoch must be a positive integer, got {self.samples_per_epoch}")
        if self.samples_per_epoch < self.batch_size:
            raise PretrainError(
                f"samples_per_epoch ({self.samples_per_epoch}) is smaller than one batch ({self.batch_size}); raise it"
            )
        if self.warmup_steps < 0:
            raise PretrainError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if not 0.0 <= self.final_lr_fraction <= 1.0:
            raise PretrainError(f"final_lr_fraction must be in [0, 1], got {self.final_lr_fraction}")
        if self.threads is not None and self.threads < 1:
            raise PretrainError(f"threads must be >= 1 (or None for torch's default), got {self.threads}")
        Augmentation(**self.augmentation)

    def invalid(self, message: str) -> PretrainError:
        return PretrainError(message)

    @property
    def schedule(self) -> Schedule:
        """The run's learning-rate schedule: linear warm-up, then cosine decay per step."""
        return Schedule("warmup-cosine", warmup_steps=self.warmup_steps, final_fraction=self.final_lr_fraction)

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
        return json.loads(json.dumps(dataclasses.asdict(self)))


@dataclass
class PretrainResult(RunResult):
    """The run's result, where it left the network's weights and their sidecar, and what the sidecar records."""

    weights: Path | None = None
    sidecar: Path | None = None
    info: dict[str, Any] = field(default_factory=dict)


def learning_rate(step: int, config: PretrainConfig) -> float:
    """The learning rate of optimiser step ``step`` (0-based): linear warm-up, then cosine decay."""
    return config.lr * config.schedule.factor(step, config.total_steps)


def select_classes(dataset: Dataset, patterns: Sequence[str], name: str | None = None) -> Dataset:
    """The sequences of ``dataset`` whose class matches one of the glob ``patterns`` (e.g. 'Opaque*')."""
    kept = dataset.filter(lambda s: any(fnmatch.fnmatchcase(s.class_name or "", p) for p in patterns), name=name)
    if not len(kept):
        raise PretrainError(
            f"no sequence of {dataset.name} (classes {dataset.classes}) matches {list(patterns)}; "
            "check the dataset root and the --classes patterns"
        )
    return kept


def describe_data(datasets: Sequence[Dataset]) -> list[dict[str, Any]]:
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


def _epoch_seed(seed: int, epoch: int) -> int:
    """The torch seed of an epoch (drives dropout), so that resuming at an epoch boundary changes nothing."""
    return int.from_bytes(hashlib.sha256(f"tomp-pretrain/{seed}/{epoch}".encode()).digest()[:7], "little")


def _configured_objective(binding: TrackerBinding, options: Mapping[str, Any], tracker: str) -> Objective:
    objective = binding.require_objective(tracker)
    if not options:
        return objective
    if not dataclasses.is_dataclass(objective):
        raise PretrainError(f"objective_options need a dataclass objective; {type(objective).__name__} is not one")
    valid = {f.name for f in dataclasses.fields(objective)}
    unknown = sorted(set(options) - valid)
    if unknown:
        raise PretrainError(f"unknown objective option(s) {unknown} for {tracker}; valid: {sorted(valid)}")
    return dataclasses.replace(objective, **options)


class PretrainJob(Job):
    """The whole network of ``config.tracker`` trained with its objective (a :class:`Job` of the loop)."""

    nan_hint = "lower --lr or raise --warmup-steps, then continue with the same command plus --resume"

    def __init__(self, datasets: Sequence[Dataset], config: PretrainConfig) -> None:
        names = [d.name for d in datasets]
        if len(set(names)) != len(names):
            raise PretrainError(
                f"datasets must have distinct names, got {names}; rename them (Dataset.filter(name=...))"
            )
        self.config = config
        self.name = f"pretrain {config.tracker}"
        self.binding = resolve_binding(config.tracker)
        self.objective = _configured_objective(self.binding, config.objective_options, config.tracker)
        self.data = describe_data(datasets)
        self.sampler = TripletSampler(
            list(datasets),
            num_train_frames=self.objective.num_train_frames,
            num_test_frames=self.objective.num_test_frames,
            max_gap=config.max_gap,
            samples_per_epoch=config.samples_per_epoch,
            seed=config.seed,
        )
        self.triplets = TripletDataset(
            self.sampler, self.binding.crop, self.binding.normalization, Augmentation(**config.augmentation)
        )
        torch.manual_seed(config.seed)
        try:
            self.net: nn.Module = self.binding.build_network(**config.network_options)
        except TypeError as exc:
            raise PretrainError(
                f"network_options {config.network_options} do not fit {config.tracker}: {exc}"
            ) from None
        if config.init_weights is not None:
            load_matching(self.net, read_safetensors(config.init_weights), f"init_weights {config.init_weights}")
        self.frozen = [resolve_submodule(self.net, path, "freeze module") for path in config.freeze]
        for module in self.frozen:
            module.requires_grad_(False)
        parameters = [p for p in self.net.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW(parameters, lr=config.lr, weight_decay=config.weight_decay)
        scheduler = config.schedule.build(optimizer, config.epochs, config.steps_per_epoch)
        self._optimization = Optimization("adamw", optimizer, parameters, scheduler, config.schedule.interval)

    @property
    def num_epochs(self) -> int:
        return self.config.epochs

    def settings(self) -> dict[str, Any]:
        return {"config": self.config.to_dict(), "data": self.data}

    def check_resume(self, saved: dict[str, Any], path: Path) -> None:
        before = {k: v for k, v in saved["config"].items() if k not in _RESUMABLE_CHANGES}
        now = {k: v for k, v in self.config.to_dict().items() if k not in _RESUMABLE_CHANGES}
        changed = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
        if changed:
            detail = ", ".join(f"{k}: {before.get(k)!r} -> {now.get(k)!r}" for k in changed)
            raise PretrainError(
                f"{path} was written by a run with other settings ({detail}); resume with the same settings, "
                "or use another out folder (or resume=False to start over)"
            )
        if saved["data"] != self.data:
            raise PretrainError(
                f"{path} was trained on other data ({saved['data']}); resume on the same sequences, or use another "
                "out folder"
            )

    def state_tensors(self) -> dict[str, torch.Tensor]:
        return unique_state_dict(self.net)

    def load_state_tensors(self, tensors: Mapping[str, torch.Tensor]) -> None:
        load_state_dict_strict(self.net, tensors, "the pretraining checkpoint")

    def optimization(self, epoch: int) -> Optimization:
        return self._optimization

    def begin_epoch(self, epoch: int) -> None:
        self.net.train()
        for module in self.frozen:
            module.eval()
        torch.manual_seed(_epoch_seed(self.config.seed, epoch))
        self.sampler.set_epoch(epoch)

    def num_batches(self, epoch: int) -> int:
        return self.config.steps_per_epoch

    def batch_size(self, epoch: int) -> int:
        return self.config.batch_size

    def batches(self, epoch: int, start: int) -> Iterable[dict[str, Any]]:
        return make_loader(
            self.triplets, self.config.batch_size, epoch, num_workers=self.config.num_workers, start_batch=start
        )

    def losses(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        return self.objective.loss(self.net, batch)


def pretrain(
    datasets: Sequence[Dataset],
    out_dir: str | os.PathLike[str],
    config: PretrainConfig,
    *,
    resume: bool = False,
    restart: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> PretrainResult:
    """Train ``config.tracker``'s whole network on ``datasets`` and write its weights into ``out_dir``.

    An ``out_dir`` that holds a run is refused unless ``resume`` (continue it exactly; a complete run is only
    re-exported) or ``restart`` (start it over) says what to do.
    ``stop_after`` ends this call after that many epochs (``complete`` is then False and only the checkpoint is
    written; call again with ``resume`` to go on).
    """
    from .. import __version__

    out = Path(out_dir)
    weights_path, sidecar_path = out / f"{config.tracker}.safetensors", out / f"{config.tracker}.json"
    previous_threads = torch.get_num_threads()
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    try:
        job = PretrainJob(datasets, config)
        loop = TrainingLoop(job, out, progress=progress)
        run: Progress = loop.run(resume=resume, stop_after=stop_after, restart=restart)
        job.net.eval()
        record = {"epoch": run.epoch, "step": run.step, "elapsed_s": run.elapsed_s, "history": run.history}
        final = run.history[-1]["losses"] if run.history else {}
        if run.epoch < config.epochs:
            return PretrainResult(
                out, run.epoch, run.step, final, run.history, complete=False, weights=weights_path,
                sidecar=sidecar_path, info={**record, **job.settings()},
            )  # fmt: skip
        info = {
            "tracker": config.tracker,
            "network_config": dataclasses.asdict(job.net.config) if hasattr(job.net, "config") else None,
            "pretrain_config": config.to_dict(),
            "data": job.data,
            "epochs": run.epoch,
            "steps": run.step,
            "wall_seconds": round(run.elapsed_s, 1),
            "history": run.history,
            "library_version": __version__,
            "torch_version": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "platform": platform.platform(),
        }
        weights = save(unique_state_dict(job.net), metadata={"format": "pt", "tracker": config.tracker})
        atomic_write_bytes(weights_path, weights)
        info["weights_sha256"] = hashlib.sha256(weights).hexdigest()
        atomic_write_text(sidecar_path, json.dumps(info, indent=1) + "\n")
        return PretrainResult(
            out, run.epoch, run.step, final, run.history, weights=weights_path, sidecar=sidecar_path, info=info
        )
    finally:
        torch.set_num_threads(previous_threads)
