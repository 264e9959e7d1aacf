"""The two-step trainer: step 1 side features alone, step 2 both streams, optional end-to-end step.

``TwoStepTrainer(fused, recipe, out_dir=...).fit()`` trains the parameters the recipe names (the
adapter, plus the tracker modules a step lists under ``finetune``) with the binding's training
objective; everything else stays frozen, in eval mode, and is verified unchanged at the end by a
checksum of every frozen tensor. The output directory holds::

    checkpoints/epoch-NNNN.pt   after every epoch (atomic; --resume continues from the newest)
    metrics.jsonl              one JSON line per step (and one per epoch with the epoch means)
    train.log                  the run's log, frozen-tensor checksums before and after included
    adapter/                   the final adapter (fa.save_adapter), adapter.json carrying recipe and losses
    tensorboard/               scalars, when the recipe asks for them and tensorboard is installed

Under torchrun every rank trains on its share of each batch, gradients are averaged, and only
rank 0 writes files.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from safetensors.torch import load_file as load_safetensors
from safetensors.torch import save as save_safetensors_bytes
from torch import nn
from tqdm import tqdm

from ..attach import FusedModel
from ..checkpoint import save_adapter
from ..data.dataset import Dataset
from ..data.processing import CropSettings, TripletDataset, make_loader
from ..data.sampling import TripletSampler
from ..fileio import atomic_write_bytes
from . import distributed as ddp
from .recipe import Recipe, RecipeError, StepSpec, check_data_roots
from .state import (
    capture_rng,
    checkpoint_path,
    combined_digest,
    frozen_checksums,
    list_checkpoints,
    load_checkpoint,
    prune_checkpoints,
    restore_rng,
    save_checkpoint,
)

logger = logging.getLogger("fusion_adapter.train")

FINETUNED_FILE = "finetuned.safetensors"
_RESUME_IGNORED = (
    "device",
    "tensorboard",
    "log_every",
    "keep_checkpoints",
    "data.num_workers",
    "tracker.checkpoint",
    "side.checkpoint",
)


class NonFiniteLossError(FloatingPointError):
    """Training stopped on a NaN/Inf loss; ``batch`` names the samples, ``checkpoint`` the last good state."""

    def __init__(self, message: str, batch: list[dict[str, Any]], checkpoint: Path | None) -> None:
        super().__init__(message)
        self.batch = batch
        self.checkpoint = checkpoint


@dataclass
class TrainResult:
    """What a finished run produced (``adapter_dir`` is None on ranks other than 0)."""

    out_dir: Path
    adapter_dir: Path | None
    epochs: int
    steps: int
    final_losses: dict[str, float]
    history: list[dict[str, Any]] = field(default_factory=list)


def build_datasets(recipe: Recipe) -> dict[str, Dataset]:
    """Load every dataset of the recipe with a positive weight (roots must exist)."""
    from ..data.readers import load_dataset

    check_data_roots(recipe)
    loaded = {}
    for spec in recipe.data.datasets:
        if spec.weight == 0:
            continue
        options = dict(spec.options)
        if spec.split is not None:
            options["split"] = spec.split
        try:
            dataset = load_dataset(spec.kind, spec.root, **options)
        except TypeError as exc:
            raise RecipeError(
                f"data.datasets[{spec.name!r}]: options {sorted(options)} do not fit the {spec.kind} reader ({exc})"
            ) from None
        # Named after the recipe entry: two entries may read the same folder with the same split.
        loaded[spec.name] = dataset.filter(lambda _: True, name=spec.name)
        if len(loaded[spec.name]) == 0:
            raise RecipeError(
                f"dataset {spec.name!r} at {spec.root} is empty after its split {spec.split!r}; "
                "check the root and split"
            )
    return loaded


def build_fused(recipe: Recipe, device: torch.device | str = "cpu") -> FusedModel:
    """Tracker network, side branch and a freshly initialised adapter, attached, on ``device``.

    Everything is built under the recipe's seed, so parts without a checkpoint (tests, demos) come
    out the same in every process and on every resume.
    """
    import fusion_adapter as fa

    from ..adapter import FeatureFusionAdapter
    from ..side import side_dims

    torch.manual_seed(recipe.seed)

    tracker_kwargs = recipe.tracker.factory_kwargs()
    side_kwargs = recipe.side.factory_kwargs()
    binding = fa.trackers.get(recipe.tracker.name)
    net = fa.trackers.create(recipe.tracker.name, **tracker_kwargs).to(device)
    side = fa.side_branches.create(recipe.side.name, **side_kwargs).to(device)
    config = recipe.adapter_config(binding.feature_dim, side_dims(side))
    adapter = FeatureFusionAdapter.from_config(config)
    return fa.attach(net, adapter, side, tracker=recipe.tracker.name)


def load_finetuned(net: nn.Module, directory: str | os.PathLike) -> list[str]:
    """Load the tracker weights an end-to-end step trained (``finetuned.safetensors`` beside the adapter)."""
    path = Path(directory) / FINETUNED_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: this adapter was trained without a finetune step")
    state = load_safetensors(path)
    own = dict(net.named_parameters())
    unknown = sorted(set(state) - set(own))
    if unknown:
        raise ValueError(f"{path} holds parameters this network does not have: {unknown[:5]}")
    with torch.no_grad():
        for name, value in state.items():
            own[name].copy_(value)
    return sorted(state)


class TwoStepTrainer:
    """Trains a FusedModel's adapter (and named tracker parts) step by step as the recipe says.

    ``out_dir`` defaults to ``runs/<recipe name>``; ``datasets`` maps the recipe's dataset names to
    loaded datasets (default: load them from their roots); ``objective`` replaces the binding's
    training objective (it must declare the crop attributes of the ToMP objective's interface).
    """

    def __init__(
        self,
        fused: FusedModel,
        recipe: Recipe,
        *,
        out_dir: str | os.PathLike | None = None,
        datasets: Mapping[str, Dataset] | None = None,
        objective: Callable[..., Any] | None = None,
        progress: bool = True,
    ) -> None:
        if not isinstance(fused, FusedModel):
            raise TypeError(f"TwoStepTrainer trains a fa.FusedModel (from fa.attach), got {type(fused).__name__}")
        self.fused = fused
        self.recipe = recipe
        self.out_dir = Path(out_dir) if out_dir is not None else Path("runs") / recipe.name
        self.progress = progress
        self.objective = objective if objective is not None else getattr(fused.binding, "objective", None)
        if self.objective is None:
            raise ValueError(
                f"tracker {fused.tracker_name or '(HookSpec)'} has no training objective; "
                "attach with tracker=NAME of a "
                "binding that has one, or pass objective=..."
            )
        self.crop = CropSettings.from_objective(self.objective)
        self.datasets = dict(datasets) if datasets is not None else build_datasets(recipe)
        self.specs = [s for s in recipe.data.datasets if s.weight > 0]
        missing = [s.name for s in self.specs if s.name not in self.datasets]
        if missing:
            raise RecipeError(f"no loaded dataset for recipe dataset(s) {missing}; pass them in datasets=")
        self.device = next(fused.net.parameters()).device
        self.plan = [(index, epoch) for index, step in enumerate(recipe.steps) for epoch in range(step.epochs)]
        finetuned = {path for step in recipe.steps for path in step.finetune}
        for path in finetuned:
            self._module(path)
        self.frozen_exclude = [f"net.{p}" for p in sorted(finetuned)]
        self.checkpoint_dir = self.out_dir / "checkpoints"
        self.main = ddp.rank() == 0
        self._samplers: dict[int, TripletSampler] = {}

    # ----------------------------------------------------------------------------------- setup
    def _module(self, path: str) -> nn.Module:
        try:
            return self.fused.net.get_submodule(path)
        except AttributeError:
            import difflib

            names = [n for n, _ in self.fused.net.named_modules() if n]
            close = difflib.get_close_matches(path, names, n=3)
            raise RecipeError(
                f"finetune module {path!r} is not part of the tracker network"
                + (f"; close matches: {', '.join(close)}" if close else "; give a dotted path from net.named_modules()")
            ) from None

    def _sampler(self, stage_index: int) -> TripletSampler:
        if stage_index not in self._samplers:
            step = self.recipe.steps[stage_index]
            self._samplers[stage_index] = TripletSampler(
                [self.datasets[s.name] for s in self.specs],
                [s.weight for s in self.specs],
                num_train_frames=int(getattr(self.objective, "num_train_frames", 2)),
                num_test_frames=int(getattr(self.objective, "num_test_frames", 1)),
                max_gap=self.recipe.data.max_gap,
                samples_per_epoch=step.samples_per_epoch,
                seed=self.recipe.seed,
            )
        return self._samplers[stage_index]

    def _configure(self, step: StepSpec) -> tuple[torch.optim.Optimizer, Any, list[nn.Parameter]]:
        """Freeze everything but the adapter and this step's finetune modules; a fresh optimizer and schedule."""
        adapter = self.fused.adapter
        adapter.side_only = step.side_only
        for root in (self.fused.net, self.fused.side):
            root.requires_grad_(False)
        tuned: list[nn.Parameter] = []
        for path in step.finetune:
            for p in self._module(path).parameters():
                if not p.requires_grad:
                    p.requires_grad_(True)
                    tuned.append(p)
        groups = [{"params": list(adapter.parameters()), "lr": step.lr, "weight_decay": step.weight_decay}]
        if tuned:
            groups.append({"params": tuned, "lr": step.finetune_lr, "weight_decay": step.weight_decay})
        optimizer = torch.optim.AdamW(groups)
        if step.scheduler == "step":
            scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=step.lr_step, gamma=step.lr_gamma)
        elif step.scheduler == "cosine":
            scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=step.epochs)
        else:
            scheduler = torch.optim.lr_scheduler.ConstantLR(optimizer, factor=1.0, total_iters=0)
        return optimizer, scheduler, [p for g in groups for p in g["params"]]

    def _train_mode(self, step: StepSpec) -> None:
        self.fused.train()
        for path in step.finetune:
            module = self._module(path)
            module.train()
            for sub in module.modules():
                if isinstance(sub, nn.modules.batchnorm._BatchNorm):
                    sub.eval()

    def _precision(self) -> tuple[bool, torch.dtype | None]:
        wanted = self.recipe.precision
        if wanted == "fp32":
            return False, None
        if self.device.type != "cuda":
            logger.info("precision=%s applies on CUDA only; training in fp32 on %s", wanted, self.device)
            return False, None
        return True, torch.bfloat16 if wanted == "bf16" else torch.float16

    # ------------------------------------------------------------------------------- logging
    def _open_outputs(self, resume_step: int | None) -> None:
        self._handlers: list[logging.Handler] = []
        self._metrics = None
        self._writer = None
        if not self.main:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        file_handler = logging.FileHandler(self.out_dir / "train.log")
        file_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        self._handlers.append(file_handler)
        if self.progress:
            stream = logging.StreamHandler(sys.stderr)
            stream.setFormatter(logging.Formatter("%(message)s"))
            self._handlers.append(stream)
        for handler in self._handlers:
            logger.addHandler(handler)
        logger.setLevel(logging.INFO)
        metrics_path = self.out_dir / "metrics.jsonl"
        if resume_step is not None and metrics_path.is_file():
            kept = [
                line
                for line in metrics_path.read_text().splitlines()
                if line.strip() and json.loads(line).get("step", 0) <= resume_step
            ]
            atomic_write_bytes(metrics_path, "".join(line + "\n" for line in kept).encode())
        elif metrics_path.exists():
            metrics_path.unlink()
        self._metrics = open(metrics_path, "a", buffering=1)
        if self.recipe.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                logger.warning(
                    "recipe asks for TensorBoard but it is not installed (pip install tensorboard); skipping it"
                )
            else:
                self._writer = SummaryWriter(self.out_dir / "tensorboard")

    def _close_outputs(self) -> None:
        for handler in getattr(self, "_handlers", []):
            logger.removeHandler(handler)
            handler.close()
        if getattr(self, "_metrics", None) is not None:
            self._metrics.close()
        if getattr(self, "_writer", None) is not None:
            self._writer.close()

    def _record(self, entry: dict[str, Any]) -> None:
        if self._metrics is not None:
            self._metrics.write(json.dumps(entry, sort_keys=True) + "\n")
        if self._writer is not None and "step" in entry:
            for key, value in entry.items():
                if isinstance(value, float):
                    self._writer.add_scalar(f"{entry.get('event', 'train')}/{key}", value, entry["step"])

    # ---------------------------------------------------------------------------------- train
    def fit(self, resume: bool = False) -> TrainResult:
        """Run every remaining epoch of every step and save the final adapter; ``resume`` continues the
        newest checkpoint in ``out_dir`` exactly (same weights as a run that was never interrupted)."""
        checkpoint, checkpoint_file = self._resume_state(resume)
        self._open_outputs(None if checkpoint is None else int(checkpoint["step"]))
        try:
            return self._fit(checkpoint, checkpoint_file)
        finally:
            self._close_outputs()

    def _resume_state(self, resume: bool) -> tuple[dict[str, Any] | None, Path | None]:
        found = list_checkpoints(self.checkpoint_dir)
        if not resume:
            if found or (self.out_dir / "adapter").exists():
                raise FileExistsError(
                    f"{self.out_dir} already holds a training run; continue it with fit(resume=True) (--resume on the "
                    "command line) or choose another output folder"
                )
            return None, None
        if not found:
            raise FileNotFoundError(
                f"resume: no checkpoint in {self.checkpoint_dir}; start without resume (--resume) or point the "
                "output folder (--out) at the run"
            )
        path = found[-1][1]
        state = load_checkpoint(path)
        differences = _recipe_differences(state["recipe"], self.recipe.to_dict())
        if differences:
            raise RecipeError(
                f"{path} was written by a different recipe ({'; '.join(differences[:5])}); resume with the recipe the "
                "run was started with or start a new --out"
            )
        if len(state["rng"]) != ddp.world_size():
            raise RuntimeError(
                f"{path} was written by {len(state['rng'])} process(es); resume with the same number "
                f"(torchrun --nproc-per-node {len(state['rng'])})"
            )
        return state, path

    def _fit(self, checkpoint: dict[str, Any] | None, last_good: Path | None) -> TrainResult:
        adapter = self.fused.adapter
        start_epoch, step_count, history = 0, 0, []
        if checkpoint is not None:
            adapter.load_state_dict(checkpoint["adapter"])
            self._load_finetuned_state(checkpoint["finetuned"])
            start_epoch, step_count, history = (
                int(checkpoint["epoch"]),
                int(checkpoint["step"]),
                list(checkpoint["history"]),
            )
            logger.info(
                "resuming %s after epoch %d (step %d) from %s", self.recipe.name, start_epoch, step_count, last_good
            )
        modules = {"net": self.fused.net, "side": self.fused.side}
        before = frozen_checksums(modules, self.frozen_exclude)
        if checkpoint is not None and checkpoint.get("frozen_sha256") not in (None, combined_digest(before)):
            raise RuntimeError(
                f"the frozen tracker/side weights differ from those the run in {self.out_dir} was trained with; "
                "resume with the same tracker and side-branch checkpoints"
            )
        logger.info(
            "frozen tensors before training: %d, sha256 %s | %s",
            len(before),
            combined_digest(before),
            self.fused.trainable_parameters_report(),
        )
        ddp.broadcast_parameters(adapter.parameters())
        amp, amp_dtype = self._precision()
        scaler = torch.amp.GradScaler("cuda") if amp and amp_dtype == torch.float16 else None
        optimizer = scheduler = None
        params: list[nn.Parameter] = []
        current_stage = -1
        final_losses: dict[str, float] = history[-1]["losses"] if history else {}
        total = len(self.plan)
        for epoch in range(start_epoch, total):
            stage_index, stage_epoch = self.plan[epoch]
            step = self.recipe.steps[stage_index]
            if stage_index != current_stage:
                optimizer, scheduler, params = self._configure(step)
                current_stage = stage_index
                if checkpoint is not None and epoch == start_epoch and int(checkpoint["stage"]) == stage_index:
                    optimizer.load_state_dict(checkpoint["optimizer"])
                    scheduler.load_state_dict(checkpoint["scheduler"])
                    if scaler is not None and checkpoint.get("scaler"):
                        scaler.load_state_dict(checkpoint["scaler"])
                logger.info(
                    "step %d/%d %r: side_only=%s, %d epoch(s) x %d samples, batch %d, lr %g%s",
                    stage_index + 1,
                    len(self.recipe.steps),
                    step.name,
                    step.side_only,
                    step.epochs,
                    step.samples_per_epoch,
                    step.batch_size,
                    step.lr,
                    f", finetune {step.finetune} at lr {step.finetune_lr:g}" if step.finetune else "",
                )
            if checkpoint is not None and epoch == start_epoch:
                restore_rng(checkpoint["rng"][ddp.rank()])
            sampler = self._sampler(stage_index)
            sampler.set_epoch(epoch)
            loader = make_loader(
                TripletDataset(sampler, self.crop, self.recipe.augment),
                step.batch_size,
                epoch,
                rank=ddp.rank(),
                world_size=ddp.world_size(),
                num_workers=self.recipe.data.num_workers,
                pin_memory=self.device.type == "cuda",
            )
            self._train_mode(step)
            sums: dict[str, float] = {}
            bar = tqdm(
                loader,
                desc=f"{step.name} {stage_epoch + 1}/{step.epochs}",
                unit="batch",
                disable=not (self.main and self.progress),
                dynamic_ncols=True,
                leave=True,
            )
            started = time.perf_counter()
            for batch_index, batch in enumerate(bar):
                step_count += 1
                stats = self._train_step(
                    batch, step, optimizer, params, scaler, amp, amp_dtype, epoch, batch_index, step_count, last_good
                )
                for key, value in stats.items():
                    sums[key] = sums.get(key, 0.0) + value
                running = {k: v / (batch_index + 1) for k, v in sums.items()}
                bar.set_postfix({k: f"{v:.4g}" for k, v in running.items()})
                if step_count % self.recipe.log_every == 0:
                    elapsed = time.perf_counter() - started
                    self._record(
                        {
                            "step": step_count,
                            "epoch": epoch + 1,
                            "stage": step.name,
                            "batch": batch_index,
                            "lr": optimizer.param_groups[0]["lr"],
                            **stats,
                            "samples_per_s": (batch_index + 1) * step.batch_size / max(elapsed, 1e-9),
                        }
                    )
            bar.close()
            batches = max(len(loader), 1)
            final_losses = {k: v / batches for k, v in sums.items()}
            scheduler.step()
            history.append({"epoch": epoch + 1, "stage": step.name, "step": step_count, "losses": final_losses})
            self._record({"event": "epoch", "step": step_count, "epoch": epoch + 1, "stage": step.name, **final_losses})
            logger.info("epoch %d/%d (%s) done: %s", epoch + 1, total, step.name, _format(final_losses))
            rng_states = ddp.gather_bytes(capture_rng())
            last_good = checkpoint_path(self.checkpoint_dir, epoch + 1)
            if self.main:
                save_checkpoint(
                    last_good,
                    {
                        "recipe": self.recipe.to_dict(),
                        "epoch": epoch + 1,
                        "step": step_count,
                        "stage": stage_index,
                        "adapter": {k: v.detach().cpu().clone() for k, v in adapter.state_dict().items()},
                        "finetuned": self._finetuned_state(),
                        "optimizer": optimizer.state_dict(),
                        "scheduler": scheduler.state_dict(),
                        "scaler": scaler.state_dict() if scaler is not None else {},
                        "rng": rng_states,
                        "sampler": sampler.state_dict(),
                        "history": history,
                        "frozen_sha256": combined_digest(before),
                    },
                )
                prune_checkpoints(self.checkpoint_dir, self.recipe.keep_checkpoints)
            ddp.barrier()
        after = frozen_checksums(modules, self.frozen_exclude)
        changed = sorted(name for name in before if before[name] != after.get(name))
        logger.info(
            "frozen tensors after training: %d, sha256 %s (%s)",
            len(after),
            combined_digest(after),
            "unchanged" if not changed else f"{len(changed)} CHANGED",
        )
        if changed:
            raise RuntimeError(
                f"frozen tensors changed during training: {changed[:5]}{' ...' if len(changed) > 5 else ''}; "
                "something outside the optimizer updates them (BatchNorm in train mode, in-place ops in a hook)"
            )
        adapter_dir = self._save_final(final_losses, step_count, history, combined_digest(after)) if self.main else None
        ddp.barrier()
        return TrainResult(self.out_dir, adapter_dir, len(history), step_count, final_losses, history)

    def _train_step(
        self,
        batch: dict[str, Any],
        step: StepSpec,
        optimizer: torch.optim.Optimizer,
        params: list[nn.Parameter],
        scaler: Any,
        amp: bool,
        amp_dtype: torch.dtype | None,
        epoch: int,
        batch_index: int,
        step_count: int,
        last_good: Path | None,
    ) -> dict[str, float]:
        inputs = {k: v.to(self.device, non_blocking=True) for k, v in batch.items() if isinstance(v, torch.Tensor)}
        problem = None
        loss, stats = None, {}
        with torch.autocast(device_type=self.device.type, dtype=amp_dtype, enabled=amp), _anchoring(
            self.fused.adapter, step.anchor_weight
        ) as anchor:
            try:
                loss, stats = self.objective(self.fused, inputs)
                if anchor.terms:
                    loss, stats = anchor.add_to(loss, stats)
            except FloatingPointError as exc:
                problem = str(exc)
        finite = loss is not None and bool(torch.isfinite(loss.detach()).all())
        if not ddp.all_true(finite, self.device):
            self._stop(
                batch,
                epoch,
                batch_index,
                step_count,
                last_good,
                problem
                or (
                    f"loss {float(loss.detach()) if loss is not None else 'NaN'}"
                    if not finite
                    else "a non-finite loss on another rank"
                ),
            )
        optimizer.zero_grad(set_to_none=True)
        (scaler.scale(loss) if scaler is not None else loss).backward()
        ddp.average_gradients(params)
        if step.grad_clip is not None:
            if scaler is not None:
                scaler.unscale_(optimizer)
            torch.nn.utils.clip_grad_norm_(params, step.grad_clip)
        if scaler is not None:
            scaler.step(optimizer)
            scaler.update()
        else:
            optimizer.step()
        keys = sorted(k for k, v in stats.items() if isinstance(v, (int, float)))
        values = ddp.mean_over_ranks([float(stats[k]) for k in keys], self.device)
        return dict(zip(keys, values, strict=True))

    def _stop(
        self, batch: dict[str, Any], epoch: int, batch_index: int, step_count: int, last_good: Path | None, what: str
    ) -> None:
        samples = batch.get("meta", [])
        named = ", ".join(f"{m['sequence']} frames {m['frames']}" for m in samples[:4]) + (
            " ..." if len(samples) > 4 else ""
        )
        message = (
            f"non-finite training loss ({what}) at epoch {epoch + 1}, batch {batch_index} (step {step_count}) with "
            f"samples [{named}]; training stopped and the last good checkpoint is "
            f"{last_good if last_good is not None else 'none (no epoch finished yet)'}. Lower the learning rate, set "
            "grad_clip in the recipe's step, or check those frames' boxes, then rerun with --resume"
        )
        self._record(
            {
                "event": "stopped",
                "step": step_count,
                "epoch": epoch + 1,
                "batch": batch_index,
                "reason": what,
                "samples": samples,
            }
        )
        logger.error(message)
        raise NonFiniteLossError(message, samples, last_good)

    # ------------------------------------------------------------------------------ outputs
    def _finetuned_names(self) -> list[str]:
        paths = sorted({p for step in self.recipe.steps for p in step.finetune})
        return [n for n, _ in self.fused.net.named_parameters() if any(n == p or n.startswith(p + ".") for p in paths)]

    def _finetuned_state(self) -> dict[str, torch.Tensor]:
        own = dict(self.fused.net.named_parameters())
        return {n: own[n].detach().cpu().clone() for n in self._finetuned_names()}

    def _load_finetuned_state(self, state: dict[str, torch.Tensor]) -> None:
        own = dict(self.fused.net.named_parameters())
        with torch.no_grad():
            for name, value in state.items():
                own[name].copy_(value)

    def _save_final(self, losses: dict[str, float], steps: int, history: list[dict[str, Any]], frozen_sha: str) -> Path:
        directory = self.out_dir / "adapter"
        save_adapter(
            directory,
            self.fused.adapter,
            tracker=self.recipe.tracker.name,
            side=self.recipe.side.name,
            side_config=self.recipe.side.factory_kwargs(),
            recipe=self.recipe.to_dict(),
            final_losses=losses,
            steps=steps,
            epochs=len(history),
            history=history,
            frozen_sha256=frozen_sha,
        )
        tuned = self._finetuned_state()
        if tuned:
            atomic_write_bytes(directory / FINETUNED_FILE, save_safetensors_bytes(tuned))
        logger.info("saved the adapter to %s (%s)", directory, _format(losses))
        return directory


def _format(values: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in sorted(values.items())) or "no batches"


def _recipe_differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Keys whose values differ between two recipe dicts, ignoring what may change on resume
    (file locations, workers, device, logging)."""

    def flatten(value: Any, prefix: str = "") -> dict[str, Any]:
        if isinstance(value, dict):
            out = {}
            for key, item in value.items():
                out.update(flatten(item, f"{prefix}.{key}" if prefix else str(key)))
            return out
        if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            out = {}
            for i, item in enumerate(value):
                out.update(flatten(item, f"{prefix}[{i}]"))
            return out
        return {prefix: value}

    def relevant(key: str) -> bool:
        if key in _RESUME_IGNORED:
            return False
        return not (key.startswith("data.datasets[") and key.endswith(".root"))

    a, b = flatten(old), flatten(new)
    keys = sorted(k for k in set(a) | set(b) if relevant(k))
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in keys if not _same(a.get(k), b.get(k))]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


class _Anchor:
    """Cosine distances between the adapter's outputs and the frozen features they replace, per call."""

    def __init__(self, weight: float) -> None:
        self.weight = weight
        self.terms: list[torch.Tensor] = []

    def record(self, module: nn.Module, args: tuple, output: torch.Tensor) -> None:
        main = args[0].detach().flatten(1).float()
        self.terms.append(1.0 - F.cosine_similarity(output.flatten(1).float(), main, dim=1).mean())

    def add_to(self, loss: torch.Tensor, stats: dict[str, float]) -> tuple[torch.Tensor, dict[str, float]]:
        distance = torch.stack(self.terms).mean()
        total = loss + self.weight * distance
        return total, {**stats, "loss_anchor": float(distance.detach()), "loss": float(total.detach())}


@contextlib.contextmanager
def _anchoring(adapter: nn.Module, weight: float) -> Iterator[_Anchor]:
    """Record the anchoring term while the objective runs (nothing at weight 0); the hook is always removed."""
    anchor = _Anchor(weight)
    handle = adapter.register_forward_hook(anchor.record) if weight > 0 else None
    try:
        yield anchor
    finally:
        if handle is not None:
            handle.remove()
