"""The two-step trainer: step 1 side features alone, step 2 both streams, optional end-to-end step.

``TwoStepTrainer(fused, recipe, out_dir=...).fit()`` trains the parameters the recipe names (the
adapter, plus the tracker modules a step lists under ``finetune``, which train as the fused model's
``modules_to_save`` copies) with the tracker binding's training objective on crops its binding describes;
everything else stays frozen, in eval mode, and is verified unchanged at the end by a checksum of every
frozen tensor. It is a :class:`~.loop.Job` of the shared training loop, so the output directory holds::

    checkpoints/epoch-NNNN.safetensors   after every epoch (atomic; --resume continues from the newest)
    checkpoints/interrupted.safetensors  after Ctrl-C, the position inside the epoch included
    metrics.jsonl                        one JSON line per step (and one per epoch with the epoch means)
    train.log                            the run's log, frozen-tensor checksums before and after included
    adapter/                             the final fused model's save (FusedModel.save): what fa.load_fused reads
    tensorboard/                         scalars, when the recipe asks for them and tensorboard is installed

Under torchrun every rank trains on its share of each batch, gradients are averaged, and only
rank 0 writes files.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .. import precision as precisions
from ..attach import FusedModel
from ..data.dataset import Dataset
from ..data.processing import TripletDataset, make_loader
from ..data.sampling import TripletSampler
from ..errors import ExistingRunError, OptionError, StateError, UnknownNameError
from ..sensor import SensorMismatchError, check_sensor, describe_sensor, sensor_record
from ..spec import resolve_submodule
from ..state_dict import combined_digest, frozen_part_checksums
from . import distributed as ddp
from .checkpoints import prefixed
from .loop import Job, NonFiniteLossError, Optimization, Progress, TrainingLoop, format_losses
from .recipe import Recipe, RecipeError, check_data_roots
from .run import RunResult

logger = logging.getLogger("fusion_adapter.train")

#: Recipe keys a checkpoint of an older release may lack, and the value that means.
_RESUME_DEFAULTS = {
    "autocast_tracker": False, "allow_sensor_mismatch": False, "steps[].distill_weight": 0.0,
    "steps[].feature_distill_weight": 0.0, "data.datasets[].distill": False,
}  # fmt: skip
_RESUME_IGNORED = (
    "device",
    "tensorboard",
    "log_every",
    "keep_checkpoints",
    "data.num_workers",
    "tracker.checkpoint",
    "side.checkpoint",
    "tracker.options.pretrained",  # --tracker-checkpoint drops it; the frozen weights' checksum is compared anyway
    "side.options.pretrained",
)

__all__ = ["NonFiniteLossError", "TrainResult", "TwoStepTrainer", "build_datasets", "build_fused"]


@dataclass
class TrainResult(RunResult):
    """What a finished run produced: the run's result and where the saved adapter went (None on ranks other
    than 0)."""

    adapter_dir: Path | None = None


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


def training_sensor(
    expected: Mapping[str, Any] | None, datasets: Mapping[str, Dataset], allow_mismatch: bool = False
) -> dict[str, Any] | None:
    """The second sensor the datasets carry (one for all of them), checked against what the side branches read
    (``expected``); what the trained adapter records and tracking later checks frames against."""
    found: dict[str, dict[str, Any] | None] = {}
    for name, dataset in datasets.items():
        records = {json.dumps(sensor_record(s.meta.get("aux")), sort_keys=True) for s in dataset}
        if len(records) > 1:
            raise RecipeError(
                f"dataset {name!r} mixes sequences of different second sensors or preparations ({sorted(records)}); "
                "load it with one reader and one preparation"
            )
        found[name] = json.loads(records.pop()) if records else None
    if len({json.dumps(r, sort_keys=True) for r in found.values()}) > 1:
        listed = "; ".join(f"{name}: {describe_sensor(r)}" for name, r in found.items())
        raise RecipeError(f"the recipe's datasets carry different second sensors ({listed}); train on one")
    record = next(iter(found.values()), None)
    if not allow_mismatch:
        try:
            check_sensor(
                expected, record, f"the training data ({', '.join(found)})",
                "train on the sensor and preparation the side branch reads (the dataset kind, and e.g. depth form "
                "'gray' for a 1-channel branch), use a branch made for this sensor, or set allow_sensor_mismatch = "
                "true in the recipe if you mean to",
            )  # fmt: skip
        except SensorMismatchError as exc:
            raise RecipeError(str(exc)) from None
    return record


def build_fused(recipe: Recipe, device: torch.device | str = "cpu") -> FusedModel:
    """Tracker network, side branch and a freshly initialised adapter, attached, on ``device``; the modules the
    recipe's steps fine-tune are the fused model's ``modules_to_save``.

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
    try:
        net = fa.trackers.create(recipe.tracker.name, **tracker_kwargs).to(device)
    except OptionError as exc:
        raise RecipeError(f"[tracker] options: {exc}") from None
    try:
        side = fa.side_branches.create(recipe.side.name, **side_kwargs).to(device)
    except OptionError as exc:
        raise RecipeError(f"[side] options: {exc}") from None
    config = recipe.adapter_config(binding, side_dims(side))
    adapter = FeatureFusionAdapter.from_config(config)
    finetuned = sorted({path for step in recipe.steps for path in step.finetune})
    try:
        return fa.attach(net, adapter, side, tracker=recipe.tracker.name, modules_to_save=finetuned)
    except UnknownNameError as exc:
        raise RecipeError(str(exc)) from None


class TwoStepTrainer(Job):
    """Trains a FusedModel's adapter (and named tracker parts) step by step as the recipe says.

    ``out_dir`` defaults to ``runs/<recipe name>``; ``datasets`` maps the recipe's dataset names to
    loaded datasets (default: load them from their roots). Frame counts, crops, normalisation and the
    loss come from the tracker binding the model was attached with.
    """

    nan_hint = (
        "lower the learning rate, set grad_clip in the recipe's step, or check those frames' boxes, "
        "then rerun with --resume"
    )

    def __init__(
        self,
        fused: FusedModel,
        recipe: Recipe,
        *,
        out_dir: str | os.PathLike | None = None,
        datasets: Mapping[str, Dataset] | None = None,
        progress: bool = True,
    ) -> None:
        if not isinstance(fused, FusedModel):
            raise TypeError(f"TwoStepTrainer trains a fa.FusedModel (from fa.attach), got {type(fused).__name__}")
        if fused.binding is None:
            raise RecipeError("the fused model was attached with a HookSpec; attach with tracker=NAME to train it")
        self.fused = fused
        self.recipe = recipe
        self.name = recipe.name
        self.out_dir = Path(out_dir) if out_dir is not None else Path("runs") / recipe.name
        self.objective = _recipe_objective(fused.binding, recipe, fused.tracker_name or recipe.tracker.name)
        self._distilled = {s.name for s in recipe.data.datasets if s.distill}
        if any(step.distill_weight > 0 for step in recipe.steps) and not hasattr(self.objective, "distillation"):
            raise RecipeError(
                f"distill_weight needs an objective that can compare two training passes; "
                f"{type(self.objective).__name__} has no distillation(): set distill_weight = 0"
            )
        held = [step.name for step in recipe.steps if step.feature_distill_weight > 0]
        if held and not self._distilled:
            raise RecipeError(
                f"steps {held} set feature_distill_weight, which holds the features of the datasets marked distill "
                "to the frozen ones, but no dataset is: mark the ones the side branch has nothing to add to "
                "(e.g. opaque sequences) with distill = true, or set feature_distill_weight = 0"
            )
        self.crop = fused.binding.crop
        self.normalization = fused.binding.normalization
        self.datasets = dict(datasets) if datasets is not None else build_datasets(recipe)
        self.specs = [s for s in recipe.data.datasets if s.weight > 0]
        missing = [s.name for s in self.specs if s.name not in self.datasets]
        if missing:
            raise RecipeError(f"no loaded dataset for recipe dataset(s) {missing}; pass them in datasets=")
        if fused.aux_channels:
            fused.sensor = training_sensor(
                fused.sensor, {s.name: self.datasets[s.name] for s in self.specs}, recipe.allow_sensor_mismatch
            )
        self.device = next(fused.net.parameters()).device
        self.plan = [(index, epoch) for index, step in enumerate(recipe.steps) for epoch in range(step.epochs)]
        finetuned = sorted({path for step in recipe.steps for path in step.finetune})
        for path in finetuned:
            self._module(path)
        missing = sorted(set(finetuned) - set(fused.modules_to_save))
        if missing:
            raise RecipeError(
                f"the recipe fine-tunes {missing}, which the fused model does not hold as modules_to_save; build it "
                f"with fa.train.build_fused(recipe), or attach with modules_to_save={finetuned}"
            )
        self._samplers: dict[int, TripletSampler] = {}
        self._frozen_before: dict[str, str] = {}
        # The adapter (and side branch) train in the recipe's precision: autocast over float32 master weights
        # and optimizer state; the frozen tracker computes in float32, as it does when the adapter is used.
        self.precision = precisions.resolve(recipe.precision, self.device)
        fused.precision = self.precision
        whole = recipe.autocast_tracker and self.precision.reduced
        # The whole step under autocast: the frozen tracker's weights cast once (not on every call) for it.
        self._tracker_weights = (
            precisions.LowPrecisionWeights(fused.net, self.precision.dtype, frozen_only=True, channels_last=True)
            if whole
            else None
        )
        self.loop = TrainingLoop(
            self,
            self.out_dir,
            device=self.device,
            progress=progress,
            keep=recipe.keep_checkpoints,
            log_every=recipe.log_every,
            tensorboard=recipe.tensorboard,
            autocast=self.precision.dtype if whole else None,
            grad_scaler=self.precision.name == "fp16",
        )

    # ------------------------------------------------------------------------------- the job
    @property
    def num_epochs(self) -> int:
        return len(self.plan)

    def settings(self) -> dict[str, Any]:
        return {
            "recipe": self.recipe.to_dict(),
            "frozen_sha256": self._frozen_digest(),
            "precision": self.precision.name,
        }

    def check_resume(self, saved: dict[str, Any], path: Path) -> None:
        differences = _recipe_differences(saved["recipe"], self.recipe.to_dict())
        if differences:
            raise RecipeError(
                f"{path} was written by a different recipe ({'; '.join(differences[:5])}); resume with the recipe the "
                "run was started with or start a new --out"
            )
        if saved.get("precision", self.precision.name) != self.precision.name:
            raise RecipeError(
                f"{path} was trained in precision {saved['precision']!r} but precision={self.recipe.precision!r} gives "
                f"{self.precision.name!r} on this machine ({self.precision.describe()}); resume where it resolves the "
                f"same, or set precision = {saved['precision']!r} in the recipe"
            )
        if saved["frozen_sha256"] != self._frozen_digest():
            raise StateError(
                f"the frozen tracker/side weights differ from those the run in {self.out_dir} was trained with; "
                "resume with the same tracker and side-branch checkpoints"
            )

    def state_tensors(self) -> dict[str, torch.Tensor]:
        state = {f"adapter.{k}": v for k, v in self.fused.adapter.state_dict().items()}
        state.update({f"finetuned.{k}": p.detach().cpu().clone() for k, p in self.fused.tuned_parameters().items()})
        return state

    def load_state_tensors(self, tensors: Mapping[str, torch.Tensor]) -> None:
        self.fused.adapter.load_state_dict(prefixed(tensors, "adapter."))
        self.fused.load_tuned_parameters(prefixed(tensors, "finetuned."), "the checkpoint's fine-tuned weights")

    def epoch_label(self, epoch: int) -> str:
        return self.recipe.steps[self.plan[epoch][0]].name

    def batch_size(self, epoch: int) -> int:
        return self.recipe.steps[self.plan[epoch][0]].batch_size

    def optimization(self, epoch: int) -> Optimization:
        """The stage's optimizer: everything but the adapter and the stage's finetune modules frozen."""
        stage_index, _ = self.plan[epoch]
        step = self.recipe.steps[stage_index]
        key = f"stage-{stage_index}"
        if getattr(self, "_optimization", None) is not None and self._optimization.key == key:
            return self._optimization
        adapter = self.fused.adapter
        adapter.side_only = step.side_only
        for root in (self.fused.net, self.fused.side):
            root.requires_grad_(False)
        tuned: list[nn.Parameter] = []
        for name, p in self.fused.tuned_parameters().items():
            p.requires_grad_(any(name.startswith(path + ".") for path in step.finetune))
            if p.requires_grad:
                tuned.append(p)
        groups = [{"params": list(adapter.parameters()), "lr": step.lr, "weight_decay": step.weight_decay}]
        if tuned:
            groups.append({"params": tuned, "lr": step.finetune_lr, "weight_decay": step.weight_decay})
        optimizer = torch.optim.AdamW(groups)
        schedule = step.schedule()
        scheduler = schedule.build(optimizer, step.epochs, step.samples_per_epoch // step.batch_size)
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
        self._optimization = Optimization(
            key, optimizer, [p for g in groups for p in g["params"]], scheduler, schedule.interval, step.grad_clip
        )
        return self._optimization

    def begin_epoch(self, epoch: int) -> None:
        stage_index, _ = self.plan[epoch]
        step = self._step_spec = self.recipe.steps[stage_index]
        self.fused.train()
        for path in step.finetune:
            module = self._module(path)
            module.train()
            for sub in module.modules():
                if isinstance(sub, nn.modules.batchnorm._BatchNorm):
                    sub.eval()
        self._sampler(stage_index).set_epoch(epoch)

    def num_batches(self, epoch: int) -> int:
        step = self.recipe.steps[self.plan[epoch][0]]
        return step.samples_per_epoch // step.batch_size

    def batches(self, epoch: int, start: int) -> Iterable[dict[str, Any]]:
        stage_index, _ = self.plan[epoch]
        step = self.recipe.steps[stage_index]
        loader = make_loader(
            TripletDataset(
                self._sampler(stage_index), self.crop, self.normalization, self.recipe.augment,
                aux_channels=self.fused.aux_channels,
            ),
            step.batch_size,
            epoch,
            rank=ddp.rank(),
            world_size=ddp.world_size(),
            num_workers=self.recipe.data.num_workers,
            pin_memory=self.device.type == "cuda",
            start_batch=start,
        )
        for batch in loader:
            yield {k: v.to(self.device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}

    def losses(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        weights = self._tracker_weights.installed() if self._tracker_weights is not None else contextlib.nullcontext()
        distill = self._step_spec.distill_weight
        feature_distill = self._step_spec.feature_distill_weight
        kept = (
            torch.tensor([meta["dataset"] in self._distilled for meta in batch["meta"]])
            if distill > 0 or feature_distill > 0
            else None
        )
        with (
            _anchoring(self.fused.adapter, self._step_spec.anchor_weight) as anchor,
            _anchoring(self.fused.adapter, feature_distill, kept, "loss_feature_distill") as features,
            weights,
        ):
            if distill > 0:
                losses = _distilled(self.objective, self.fused, batch, distill, kept)
            else:
                losses = self.objective.loss(self.fused, batch)
        for term in (anchor, features):
            losses = term.add_to(losses) if term.terms else losses
        return losses

    # ----------------------------------------------------------------------------------- run
    def fit(self, resume: bool = False, restart: bool = False) -> TrainResult:
        """Run every remaining epoch of every step and save the final adapter; ``resume`` continues the
        newest checkpoint in ``out_dir`` exactly (same weights as a run that was never interrupted), ``restart``
        starts over; an ``out_dir`` that holds a run is refused without either."""
        if not resume and not restart and (self.out_dir / "adapter").exists():
            raise ExistingRunError(
                f"{self.out_dir} already holds a training run (its adapter/); continue it with --resume "
                "(fit(resume=True)), start it over with --restart, or choose another output folder"
            )
        ddp.broadcast_parameters(self.fused.adapter.parameters())
        progress = self.loop.run(resume=resume, restart=restart)
        final = progress.history[-1]["losses"] if progress.history else {}
        adapter_dir = self.out_dir / "adapter" if ddp.rank() == 0 else None
        return TrainResult(
            self.out_dir, len(progress.history), progress.step, final, progress.history, adapter_dir=adapter_dir
        )

    def on_finish(self, progress: Progress) -> None:
        """Check that nothing frozen moved, then save the adapter (and fine-tuned tracker parts)."""
        after = self._frozen_checksums()
        changed = sorted(name for name in self._frozen_before if self._frozen_before[name] != after.get(name))
        logger.info(
            "frozen tensors after training: %d, sha256 %s (%s)",
            len(after),
            combined_digest(after),
            "unchanged" if not changed else f"{len(changed)} CHANGED",
        )
        if changed:
            raise StateError(
                f"frozen tensors changed during training: {changed[:5]}{' ...' if len(changed) > 5 else ''}; "
                "something outside the optimizer updates them (BatchNorm in train mode, in-place ops in a hook)"
            )
        final = progress.history[-1]["losses"] if progress.history else {}
        self._save_final(final, progress.step, progress.history)
        ddp.barrier()

    # -------------------------------------------------------------------------------- helpers
    def on_start(self) -> None:
        digest = self._frozen_digest()
        logger.info(
            "frozen tensors before training: %d, sha256 %s | %s",
            len(self._frozen_before),
            digest,
            self.fused.trainable_parameters_report(),
        )
        logger.info(
            "precision: %s for the adapter and side branch (float32 master weights); the frozen tracker in %s",
            self.precision.describe(),
            f"{self.precision.name} (autocast_tracker)" if self._tracker_weights is not None else "float32",
        )

    def _frozen_checksums(self) -> dict[str, str]:
        return frozen_part_checksums(self.fused.net, self.fused.side)

    def _frozen_digest(self) -> str:
        if not self._frozen_before:
            self._frozen_before = self._frozen_checksums()
        return combined_digest(self._frozen_before)

    def _module(self, path: str) -> nn.Module:
        try:
            return resolve_submodule(self.fused.net, path, "finetune module")
        except UnknownNameError as exc:
            raise RecipeError(str(exc)) from None

    def _sampler(self, stage_index: int) -> TripletSampler:
        if stage_index not in self._samplers:
            step = self.recipe.steps[stage_index]
            self._samplers[stage_index] = TripletSampler(
                [self.datasets[s.name] for s in self.specs],
                [s.weight for s in self.specs],
                num_train_frames=self.objective.num_train_frames,
                num_test_frames=self.objective.num_test_frames,
                max_gap=self.recipe.data.max_gap,
                samples_per_epoch=step.samples_per_epoch,
                seed=self.recipe.seed,
            )
        return self._samplers[stage_index]

    def _save_final(self, losses: dict[str, float], steps: int, history: list[dict[str, Any]]) -> Path | None:
        if ddp.rank() != 0:
            return None
        directory = self.out_dir / "adapter"
        self.fused.save(
            directory, recipe=self.recipe.to_dict(), final_losses=losses, steps=steps, epochs=len(history), history=history
        )
        logger.info("saved the adapter to %s (%s)", directory, format_losses(losses))
        return directory


def _recipe_objective(binding: Any, recipe: Recipe, tracker: str) -> Any:
    """The binding's objective with the recipe's ``objective`` options in place."""
    from .pretrain import PretrainError, _configured_objective

    try:
        return _configured_objective(binding, recipe.objective, tracker)
    except PretrainError as exc:
        raise RecipeError(f"[objective]: {exc}") from None


def _distilled(objective: Any, fused: FusedModel, batch: dict[str, Any], weight: float, keep: torch.Tensor) -> dict:
    """The objective's loss plus ``weight`` times the distance of the fused pass's head outputs to the frozen
    tracker's (fusion disabled, no gradients) on the samples ``keep`` (B,) marks (``loss_distill``)."""
    with torch.no_grad(), fused.disabled():
        teacher = objective.forward(fused, batch)
    student = objective.forward(fused, batch)
    losses = objective.loss_of(student, batch)
    distance = objective.distillation(student, teacher, keep.to(losses["total"].device))
    return {**losses, "total": losses["total"] + weight * distance, "loss_distill": distance.detach()}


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
    a, b = ({k: d.get(k, _RESUME_DEFAULTS.get(re.sub(r"\[\d+\]", "[]", k))) for k in keys} for d in (a, b))
    return [f"{k}: {a[k]!r} -> {b[k]!r}" for k in keys if not _same(a[k], b[k])]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


class _Anchor:
    """Cosine distances between the adapter's outputs and the frozen features they replace, per call: over every
    image, or with ``keep`` (B,) over the images of the samples it marks. The adapter sees a batch's frames
    stacked frame-major (pytracking's ``images.reshape(-1, C, H, W)``), so image ``i`` belongs to sample ``i % B``."""

    def __init__(self, weight: float, keep: torch.Tensor | None = None, key: str = "loss_anchor") -> None:
        self.weight = weight
        self.keep = keep
        self.key = key
        self.terms: list[torch.Tensor] = []

    def record(self, module: nn.Module, args: tuple, output: torch.Tensor) -> None:
        main = args[0].detach().flatten(1).float()
        distance = 1.0 - F.cosine_similarity(output.flatten(1).float(), main, dim=1)
        if self.keep is None:
            self.terms.append(distance.mean())
            return
        images, samples = distance.numel(), self.keep.numel()
        if images % samples:
            raise StateError(
                f"the adapter got {images} images for a batch of {samples} samples; feature_distill_weight needs "
                "every sample's frames in each call, stacked frame-major (pytracking's images.reshape(-1, C, H, W))"
            )
        kept = self.keep.to(distance).repeat(images // samples)
        self.terms.append((distance * kept).sum() / kept.sum().clamp(min=1.0))

    def add_to(self, losses: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        distance = torch.stack(self.terms).mean()
        return {**losses, "total": losses["total"] + self.weight * distance, self.key: distance.detach()}


@contextlib.contextmanager
def _anchoring(
    adapter: nn.Module, weight: float, keep: torch.Tensor | None = None, key: str = "loss_anchor"
) -> Iterator[_Anchor]:
    """Record the anchoring term while the objective runs (nothing at weight 0); the hook is always removed."""
    anchor = _Anchor(weight, keep, key)
    handle = adapter.register_forward_hook(anchor.record) if weight > 0 else None
    try:
        yield anchor
    finally:
        if handle is not None:
            handle.remove()
