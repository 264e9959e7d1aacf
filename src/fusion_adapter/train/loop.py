"""The one training loop: adapter training, tracker pretraining and side-branch training all run in it.

A :class:`Job` says what trains (its optimizer per epoch, its batches, its loss, the state a
checkpoint must hold); :class:`TrainingLoop` does what every run needs:

- resume exactly: a checkpoint after every epoch holds the job's tensors, the optimizer (and
  scheduler) state, every rank's random-generator state and the progress, so a resumed run ends
  with the same weights as one never stopped;
- Ctrl-C (SIGINT, ``interrupts.py``) finishes the current step, writes ``checkpoints/interrupted.safetensors``
  (the position inside the epoch included) and stops with one line; a second Ctrl-C stops at once;
- a NaN/Inf loss on any rank stops the run, naming the batch and the last good checkpoint;
- one checkpoint format (``checkpoints.py``): safetensors tensors plus JSON metadata, written atomically, never
  pickled; a resume skips an unreadable (truncated) checkpoint, with a warning naming it, for the newest one;
- one run per folder (``lock.py``): ``train.lock`` (holding the pid) refuses a second run on the same folder
  while the first runs; it is removed on exit, and a lock left by a killed run is taken over;
- ``train.log``, ``metrics.jsonl`` (one line per step and per epoch), optional TensorBoard, a tqdm bar;
- under torchrun, gradients are averaged over the ranks and only rank 0 writes files.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import shutil
import sys
import time
import warnings
from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from ..binding import total_loss
from ..errors import ExistingRunError, FusionAdapterError, MissingFileError
from ..fileio import atomic_write_bytes
from . import distributed as ddp
from .checkpoints import (
    INTERRUPTED,
    ResumeWarning,
    UnreadableCheckpointError,
    checkpoint_candidates,
    checkpoint_path,
    list_checkpoints,
    load_optimizer,
    optimizer_tensors,
    prefixed,
    read_run_checkpoint,
    write_run_checkpoint,
)
from .interrupts import Interrupts, TrainingInterrupted
from .lock import RunLock
from .state import capture_rng, restore_rng

logger = logging.getLogger("fusion_adapter.train")



class NonFiniteLossError(FusionAdapterError, FloatingPointError):
    """Training stopped on a NaN/Inf loss; ``batch`` names the samples, ``checkpoint`` the last good state."""

    def __init__(self, message: str, batch: list[dict[str, Any]], checkpoint: Path | None) -> None:
        super().__init__(message)
        self.batch = batch
        self.checkpoint = checkpoint


@dataclass
class Progress:
    """Where a run stands: completed epochs, batches done inside the next one, optimizer steps, history."""

    epoch: int = 0
    batch: int = 0
    step: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)
    sums: dict[str, float] = field(default_factory=dict)
    elapsed_s: float = 0.0


@dataclass
class Optimization:
    """The optimizer an epoch trains with; the loop keeps it (and its state) while ``key`` stays the same.

    ``scheduler`` steps once per epoch or, with ``scheduler_interval="step"``, once per batch.
    """

    key: str
    optimizer: torch.optim.Optimizer
    params: list[nn.Parameter]
    scheduler: Any | None = None
    scheduler_interval: str = "epoch"
    grad_clip: float | None = None

    def __post_init__(self) -> None:
        if self.scheduler_interval not in ("epoch", "step"):
            raise FusionAdapterError(f"scheduler_interval must be 'epoch' or 'step', got {self.scheduler_interval!r}")


class Job(ABC):
    """What one training run trains; :class:`TrainingLoop` runs it (see the module docstring)."""

    #: shown in logs and the progress bar
    name: str = "training"
    #: what to do about a NaN loss, appended to the error
    nan_hint: str = "lower the learning rate, then rerun with --resume"

    @property
    @abstractmethod
    def num_epochs(self) -> int:
        """Epochs of the whole run."""

    @abstractmethod
    def settings(self) -> dict[str, Any]:
        """JSON-ready description of everything that decides the result (a resumed run must match it)."""

    @abstractmethod
    def state_tensors(self) -> dict[str, torch.Tensor]:
        """The tensors a checkpoint holds besides the optimizer's (the weights that train)."""

    @abstractmethod
    def load_state_tensors(self, tensors: Mapping[str, torch.Tensor]) -> None:
        """Restore :meth:`state_tensors`."""

    @abstractmethod
    def optimization(self, epoch: int) -> Optimization:
        """The optimizer of ``epoch``; called each epoch, a new one only matters when its key changes."""

    @abstractmethod
    def batches(self, epoch: int, start: int) -> Iterable[Any]:
        """The batches of ``epoch`` from batch ``start`` on (``start`` > 0 after an interruption)."""

    @abstractmethod
    def num_batches(self, epoch: int) -> int:
        """Batches of ``epoch``."""

    @abstractmethod
    def losses(self, batch: Any) -> dict[str, torch.Tensor]:
        """Named scalar losses of ``batch``; ``"total"`` is minimised."""

    def check_resume(self, saved: dict[str, Any], path: Path) -> None:
        """Refuse to resume a checkpoint whose :meth:`settings` differ (default: any difference)."""
        if saved != json.loads(json.dumps(self.settings())):
            changed = sorted(k for k in set(saved) | set(self.settings()) if saved.get(k) != self.settings().get(k))
            raise FusionAdapterError(f"{path} was written with other settings ({', '.join(changed)}); start a new run")

    def extra_state(self) -> dict[str, Any]:
        """JSON-ready state besides tensors (e.g. a sampler's)."""
        return {}

    def load_extra_state(self, state: Mapping[str, Any]) -> None:  # noqa: B027 (a hook; doing nothing is the default)
        """Restore :meth:`extra_state`."""

    def on_start(self) -> None:  # noqa: B027 (a hook; doing nothing is the default)
        """Called once the log is open and any checkpoint is restored, before the first epoch."""

    def on_finish(self, progress: Progress) -> None:  # noqa: B027 (a hook; doing nothing is the default)
        """Called once the last epoch is done (the log still open), e.g. to write the final weights."""

    def begin_epoch(self, epoch: int) -> None:  # noqa: B027 (a hook; doing nothing is the default)
        """Set modes, seeds and samplers for ``epoch``."""

    def before_step(self, step: int, optimization: Optimization) -> None:  # noqa: B027 (a hook; doing nothing is the default)
        """Called before optimizer step ``step`` (0-based over the run), e.g. to set a per-step learning rate."""

    def epoch_label(self, epoch: int) -> str:
        """What the progress bar and the metrics call ``epoch`` (e.g. the recipe step's name)."""
        return self.name

    def batch_size(self, epoch: int) -> int:
        """Samples per batch of ``epoch`` (for the samples/s metric)."""
        return 1

    def batch_meta(self, batch: Any) -> list[dict[str, Any]]:
        """One dict per sample of ``batch`` (dataset, sequence, frames) to name a failing batch."""
        return list(batch.get("meta", [])) if isinstance(batch, Mapping) else []


def _describe(meta: list[dict[str, Any]]) -> str:
    named = [f"{m.get('sequence', '?')} frames {m.get('frames', '?')}" for m in meta[:4]]
    return ", ".join(named) + (" ..." if len(meta) > 4 else "")


class TrainingLoop:
    """Runs a :class:`Job` in ``run_dir`` (checkpoints/, train.log, metrics.jsonl); see the module docstring.

    ``keep`` end-of-epoch checkpoints are kept; ``autocast`` (a dtype) runs the whole of the losses under
    ``torch.autocast`` on ``device`` (float16 on CUDA adds a gradient scaler); jobs that run only some modules
    in low precision (the adapter trainer) do so themselves and ask for ``grad_scaler`` when that is float16.
    The scaler's state is part of every checkpoint, so a resume stays exact.
    """

    def __init__(
        self,
        job: Job,
        run_dir: str | Path,
        *,
        device: torch.device | str = "cpu",
        progress: bool = True,
        keep: int = 2,
        log_every: int = 1,
        tensorboard: bool = False,
        autocast: torch.dtype | None = None,
        grad_scaler: bool = False,
    ) -> None:
        self.job = job
        self.run_dir = Path(run_dir)
        self.checkpoint_dir = self.run_dir / "checkpoints"
        self.device = torch.device(device)
        self.progress = progress
        self.keep = keep
        self.log_every = log_every
        self.tensorboard = tensorboard
        self.autocast = autocast
        self.grad_scaler = grad_scaler or (autocast == torch.float16 and self.device.type == "cuda")
        self.main = ddp.rank() == 0
        self.last_good: Path | None = None
        self._notes: list[tuple[str, bool]] = []  # (warning, already shown) from before the log was open

    # ------------------------------------------------------------------------------ checkpoints
    def _resume_state(self, resume: bool) -> tuple[dict[str, torch.Tensor], dict[str, Any], Path] | None:
        candidates = checkpoint_candidates(self.checkpoint_dir)
        if not resume:
            if candidates:
                raise ExistingRunError(
                    f"{self.run_dir} already holds a {self.job.name} run ({len(candidates)} checkpoint(s), the newest "
                    f"{candidates[0].name}); continue it with --resume (resume=True), start it over with --restart "
                    "(restart=True), or choose another output folder"
                )
            return None
        if not candidates:
            raise MissingFileError(
                f"resume: no checkpoint in {self.checkpoint_dir}; start without --resume or point the output "
                "folder at the run"
            )
        skipped: list[str] = []
        for path in candidates:
            try:
                tensors, metadata = read_run_checkpoint(path)
            except UnreadableCheckpointError as exc:
                skipped.append(str(exc))
                continue
            break
        else:
            raise UnreadableCheckpointError(
                f"resume: no checkpoint in {self.checkpoint_dir} is readable ({'; '.join(skipped)}); "
                "start a new run (without --resume, in another folder)"
            )
        for reason in skipped:
            note = f"resume: skipped an unreadable checkpoint, {reason.split(';')[0]}; resuming from {path} instead"
            warnings.warn(note, ResumeWarning, stacklevel=3)
            self._notes.append((note, True))
        self.job.check_resume(metadata["settings"], path)
        ranks = len(prefixed(tensors, "rng.").keys())
        if ranks != ddp.world_size():
            raise FusionAdapterError(
                f"{path} was written by {ranks} process(es); resume with the same number "
                f"(torchrun --nproc-per-node {ranks})"
            )
        return tensors, metadata, path

    def _save(self, path: Path, progress: Progress, optimization: Optimization, scaler: Any) -> None:
        rng = ddp.gather_bytes(capture_rng())
        if not self.main:
            return
        optimizer_state, groups = optimizer_tensors(optimization.optimizer)
        tensors = {f"state.{k}": v for k, v in self.job.state_tensors().items()}
        tensors.update({f"optimizer.{k}": v for k, v in optimizer_state.items()})
        tensors.update({f"rng.{rank}": payload for rank, payload in enumerate(rng)})
        write_run_checkpoint(
            path,
            tensors,
            {
                "progress": asdict(progress),
                "settings": self.job.settings(),
                "extra": self.job.extra_state(),
                "optimization": {
                    "key": optimization.key,
                    "param_groups": groups,
                    "scheduler": optimization.scheduler.state_dict() if optimization.scheduler is not None else None,
                    "scaler": scaler.state_dict() if scaler is not None else None,
                },
            },
        )

    def _save_epoch(self, progress: Progress, optimization: Optimization, scaler: Any) -> None:
        path = checkpoint_path(self.checkpoint_dir, progress.epoch)
        self._save(path, progress, optimization, scaler)
        if self.main:
            (self.checkpoint_dir / INTERRUPTED).unlink(missing_ok=True)
            for _, old in list_checkpoints(self.checkpoint_dir)[: -self.keep]:
                old.unlink(missing_ok=True)
        self.last_good = path
        ddp.barrier()

    # --------------------------------------------------------------------------------- outputs
    def _open_outputs(self, resume_step: int | None) -> None:
        self._handlers: list[logging.Handler] = []
        self._metrics = None
        self._writer = None
        if not self.main:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        file_handler = logging.FileHandler(self.run_dir / "train.log")
        file_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        self._handlers.append(file_handler)
        if self.progress:
            stream = logging.StreamHandler(sys.stderr)
            stream.setFormatter(logging.Formatter("%(message)s"))
            stream.addFilter(lambda record: not getattr(record, "log_file_only", False))
            self._handlers.append(stream)
        for handler in self._handlers:
            logger.addHandler(handler)
        logger.setLevel(logging.INFO)
        metrics_path = self.run_dir / "metrics.jsonl"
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
        if self.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                logger.warning(
                    "the run asks for TensorBoard but it is not installed (pip install tensorboard); skipping it"
                )
            else:
                self._writer = SummaryWriter(self.run_dir / "tensorboard")

    def _close_outputs(self) -> None:
        for handler in getattr(self, "_handlers", []):
            logger.removeHandler(handler)
            handler.close()
        if getattr(self, "_metrics", None) is not None:
            self._metrics.close()
        if getattr(self, "_writer", None) is not None:
            self._writer.close()

    def record(self, entry: dict[str, Any]) -> None:
        """Append one line to metrics.jsonl (and TensorBoard scalars); rank 0 only."""
        if getattr(self, "_metrics", None) is not None:
            self._metrics.write(json.dumps(entry, sort_keys=True) + "\n")
        if getattr(self, "_writer", None) is not None and "step" in entry:
            for key, value in entry.items():
                if isinstance(value, float):
                    self._writer.add_scalar(f"{entry.get('event', 'train')}/{key}", value, entry["step"])

    # ------------------------------------------------------------------------------------ run
    def run(self, resume: bool = False, stop_after: int | None = None, restart: bool = False) -> Progress:
        """Train every remaining epoch (at most ``stop_after`` in this call). A run folder that holds a run is
        refused unless ``resume`` (continue its newest checkpoint exactly) or ``restart`` (remove its checkpoints,
        log and metrics, and start over) says what to do: the one rule of every trainer and command. Returns the
        progress (``epoch < job.num_epochs`` when stopped early)."""
        if stop_after is not None and stop_after < 1:
            raise FusionAdapterError(f"stop_after must be >= 1 (or None), got {stop_after}")
        if resume and restart:
            raise FusionAdapterError("give either --resume (continue the run) or --restart (start it over), not both")
        lock = RunLock(self.run_dir) if self.main else contextlib.nullcontext()
        with lock:
            if restart and self.main:
                shutil.rmtree(self.checkpoint_dir, ignore_errors=True)
                for name in ("metrics.jsonl", "train.log"):
                    (self.run_dir / name).unlink(missing_ok=True)
            return self._run(resume, stop_after, lock if isinstance(lock, RunLock) else None)

    def _run(self, resume: bool, stop_after: int | None, lock: RunLock | None) -> Progress:
        self._notes = []
        if lock is not None and lock.stale_owner:
            owner = lock.stale_owner
            self._notes.append((f"took over {lock.path}, left by a run that is no longer running ({owner})", False))
        restored = self._resume_state(resume)
        progress = Progress() if restored is None else Progress(**restored[1]["progress"])
        self._open_outputs(None if restored is None else progress.step)
        try:
            for note, shown in self._notes:  # a note Python's warnings already showed goes to train.log only
                logger.warning(note, extra={"log_file_only": shown})
            if restored is not None:
                tensors, metadata, path = restored
                self.job.load_state_tensors(prefixed(tensors, "state."))
                self.job.load_extra_state(metadata["extra"])
                self.last_good = path
                logger.info(
                    "resuming %s after epoch %d%s (step %d) from %s",
                    self.job.name,
                    progress.epoch,
                    f", batch {progress.batch}" if progress.batch else "",
                    progress.step,
                    path,
                )
            self.job.on_start()
            end = self.job.num_epochs if stop_after is None else min(self.job.num_epochs, progress.epoch + stop_after)
            with Interrupts().installed() as interrupts:
                self._epochs(progress, end, restored, interrupts)
            if progress.epoch == self.job.num_epochs:
                self.job.on_finish(progress)
        finally:
            self._close_outputs()
        return progress

    def _epochs(self, progress: Progress, end: int, restored: Any, interrupts: Interrupts) -> None:
        scaler = torch.amp.GradScaler(self.device.type) if self.grad_scaler else None
        optimization: Optimization | None = None
        for epoch in range(progress.epoch, end):
            wanted = self.job.optimization(epoch)
            if optimization is None or wanted.key != optimization.key:
                optimization = wanted
                if restored is not None and epoch == progress.epoch:
                    saved = restored[1]["optimization"]
                    if saved["key"] == optimization.key:
                        load_optimizer(
                            optimization.optimizer, prefixed(restored[0], "optimizer."), saved["param_groups"]
                        )
                        if optimization.scheduler is not None and saved["scheduler"] is not None:
                            optimization.scheduler.load_state_dict(saved["scheduler"])
                        elif optimization.scheduler is not None:  # written before the job had a scheduler
                            catch_up(optimization, progress)
                        if scaler is not None and saved["scaler"]:
                            scaler.load_state_dict(saved["scaler"])
            # Random states are restored where they were captured: before an epoch begins for an end-of-epoch
            # checkpoint, inside the epoch (after begin_epoch) for an interruption's.
            resuming_here = restored is not None and epoch == progress.epoch
            if resuming_here and progress.batch == 0:
                restore_rng(restored[0][f"rng.{ddp.rank()}"])
            self.job.begin_epoch(epoch)
            if resuming_here and progress.batch > 0:
                restore_rng(restored[0][f"rng.{ddp.rank()}"])
            self._epoch(epoch, progress, optimization, scaler, interrupts)
            restored = None

    def _epoch(
        self, epoch: int, progress: Progress, optimization: Optimization, scaler: Any, interrupts: Interrupts
    ) -> None:
        job = self.job
        label = job.epoch_label(epoch)
        start = progress.batch
        total = job.num_batches(epoch)
        bar = tqdm(
            job.batches(epoch, start),
            desc=f"{label} {epoch + 1}/{job.num_epochs}",
            unit="batch",
            total=total,
            initial=start,
            disable=not (self.main and self.progress),
            dynamic_ncols=True,
            leave=True,
        )
        started = time.perf_counter()
        for batch_index, batch in enumerate(bar, start=start):
            stats = self._step(batch, epoch, batch_index, progress, optimization, scaler)
            for key, value in stats.items():
                progress.sums[key] = progress.sums.get(key, 0.0) + value
            progress.batch = batch_index + 1
            bar.set_postfix({k: f"{v / progress.batch:.4g}" for k, v in progress.sums.items()})
            if progress.step % self.log_every == 0:
                elapsed = time.perf_counter() - started
                self.record(
                    {
                        "step": progress.step,
                        "epoch": epoch + 1,
                        "stage": label,
                        "batch": batch_index,
                        "lr": optimization.optimizer.param_groups[0]["lr"],
                        **stats,
                        "samples_per_s": (batch_index + 1 - start) * job.batch_size(epoch) / max(elapsed, 1e-9),
                    }
                )
            if not ddp.all_true(not interrupts.requested, self.device):
                bar.close()
                self._interrupted(progress, optimization, scaler, started)
        bar.close()
        batches = max(progress.batch, 1)
        means = {k: v / batches for k, v in progress.sums.items()}
        if optimization.scheduler is not None and optimization.scheduler_interval == "epoch":
            with warnings.catch_warnings():  # a run resumed after the epoch's last batch steps no optimizer first
                warnings.filterwarnings("ignore", message=re.escape("Detected call of `lr_scheduler.step()` before"))
                optimization.scheduler.step()
        progress.elapsed_s += time.perf_counter() - started
        seconds = round(time.perf_counter() - started, 2)
        progress.history.append({"epoch": epoch + 1, "stage": label, "step": progress.step, "seconds": seconds,
                                 "losses": means})
        progress.epoch, progress.batch, progress.sums = epoch + 1, 0, {}
        self.record({"event": "epoch", "step": progress.step, "epoch": epoch + 1, "stage": label, **means})
        logger.info("epoch %d/%d (%s) done: %s", epoch + 1, job.num_epochs, label, format_losses(means))
        self._save_epoch(progress, optimization, scaler)

    def _interrupted(self, progress: Progress, optimization: Optimization, scaler: Any, started: float) -> None:
        progress.elapsed_s += time.perf_counter() - started
        path = self.checkpoint_dir / INTERRUPTED
        self._save(path, progress, optimization, scaler)
        ddp.barrier()
        message = (
            f"{self.job.name} stopped after step {progress.step} (epoch {progress.epoch + 1}, batch {progress.batch}); "
            f"{path} holds it: rerun with --resume to continue exactly"
        )
        logger.warning(message)
        raise TrainingInterrupted(message, path)

    def _step(
        self,
        batch: Any,
        epoch: int,
        batch_index: int,
        progress: Progress,
        optimization: Optimization,
        scaler: Any,
    ) -> dict[str, float]:
        self.job.before_step(progress.step, optimization)
        progress.step += 1
        problem, total, losses = None, None, {}
        try:
            with torch.autocast(self.device.type, dtype=self.autocast, enabled=self.autocast is not None):
                losses = self.job.losses(batch)
                total = total_loss(losses, type(self.job).__name__)
        except FloatingPointError as exc:
            problem = str(exc)
        finite = total is not None and bool(torch.isfinite(total.detach()).all())
        if not ddp.all_true(finite, self.device):
            what = problem or (f"loss {float(total.detach())}" if not finite else "a non-finite loss on another rank")
            self._stop(batch, epoch, batch_index, progress.step, what)
        optimizer = optimization.optimizer
        optimizer.zero_grad(set_to_none=True)
        (scaler.scale(total) if scaler is not None else total).backward()
        ddp.average_gradients(optimization.params)
        if optimization.grad_clip is not None:
            if scaler is not None:
                scaler.unscale_(optimizer)
            torch.nn.utils.clip_grad_norm_(optimization.params, optimization.grad_clip)
        if scaler is not None:
            scaler.step(optimizer)
            scaler.update()
        else:
            optimizer.step()
        if optimization.scheduler is not None and optimization.scheduler_interval == "step":
            optimization.scheduler.step()
        stats = {"loss": float(total.detach())}
        stats.update({k: float(v.detach()) for k, v in losses.items() if k != "total"})
        keys = sorted(stats)
        return dict(zip(keys, ddp.mean_over_ranks([stats[k] for k in keys], self.device), strict=True))

    def _stop(self, batch: Any, epoch: int, batch_index: int, step: int, what: str) -> None:
        meta = self.job.batch_meta(batch)
        good = self.last_good if self.last_good is not None else "none (no epoch finished yet)"
        message = (
            f"non-finite training loss ({what}) at epoch {epoch + 1}, batch {batch_index} (step {step}) with "
            f"samples [{_describe(meta)}]; training stopped and the last good checkpoint is {good}. "
            f"{self.job.nan_hint[0].upper()}{self.job.nan_hint[1:]}"
        )
        self.record({"event": "stopped", "step": step, "epoch": epoch + 1, "batch": batch_index, "reason": what,
                     "samples": meta})
        logger.error(message)
        raise NonFiniteLossError(message, meta, self.last_good)


def catch_up(optimization: Optimization, progress: Progress) -> None:
    """Step a scheduler the checkpoint holds no state of to where the run stopped (schedules are deterministic)."""
    steps = progress.step if optimization.scheduler_interval == "step" else progress.epoch
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=re.escape("Detected call of `lr_scheduler.step()` before"))
        for _ in range(steps):
            optimization.scheduler.step()


def format_losses(values: Mapping[str, float]) -> str:
    """``name value, ...`` sorted by name, for logs."""
    return ", ".join(f"{k} {v:.4g}" for k, v in sorted(values.items())) or "no batches"
