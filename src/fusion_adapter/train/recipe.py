"""Training recipes: one TOML file per adapter (tracker x side branch x adapter options x steps x data).

``load_recipe("tomp50-trans2seg", data_roots={"totb": "/data/TOTB"})`` reads and validates a recipe: a
bundled one by name (the files of ``fusion_adapter/recipes/``, which travel with the package;
:func:`bundled_recipes` lists them) or a TOML file by path. Every table maps onto a dataclass here; a key
that no dataclass field matches is an error that names it and lists the valid keys, so a typo never trains
with a silent default. Defaults are the paper's (TOTEM): AdamW lr 1e-4 and weight decay 1e-4, batch 18,
25 epochs of 4000 triplets per step.

A recipe may start from another: ``base = "tomp_tiny-synthetic"`` (a bundled name, or a path relative to
the file) takes every key of that recipe, and the file's own keys replace them: tables merge key by key,
everything else (values, lists, arrays of tables such as ``[[steps]]``) is replaced whole. ``name`` and
``description`` are the file's own.
"""

from __future__ import annotations

import difflib
import os
import types
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import tomllib

from ..adapter import AdapterConfig
from ..binding import TrackerBinding
from ..data.processing import Augmentation
from ..data.readers import dataset_kinds
from ..errors import FusionAdapterError, MissingFileError
from ..precision import PRECISIONS, PrecisionError, check_precision
from ..recipes import recipe_path
from .run import RunSettings, Schedule

SCHEDULERS = ("constant", "step", "cosine")


class RecipeError(FusionAdapterError):
    """A recipe that cannot be trained: unknown key, wrong type, missing data root, ..."""


@dataclass
class ModelSpec:
    """A registered tracker or side branch: its name, an optional weights file and factory options."""

    name: str
    checkpoint: str | None = None
    options: dict[str, Any] = field(default_factory=dict)

    def use_checkpoint(self, checkpoint: str) -> None:
        """Load the weights from ``checkpoint`` instead of what the recipe says (its ``checkpoint`` and its
        ``pretrained`` option, the bundled weights, both give way)."""
        self.checkpoint = checkpoint
        self.options.pop("pretrained", None)

    def factory_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for the registry's ``create``: the options plus ``checkpoint`` when set."""
        kwargs = dict(self.options)
        if self.checkpoint:
            kwargs["checkpoint"] = self.checkpoint
        return kwargs


@dataclass
class DatasetSpec:
    """One training dataset: ``kind`` names its reader, ``root`` may come from ``--data SOURCE=PATH``.

    ``source`` (default: ``name``) is the ``--data`` key; entries that cut different splits out of one
    folder share it, so the folder is given once. ``distill`` marks a dataset whose samples the steps with a
    ``distill_weight`` distil the frozen tracker's head outputs on, and whose features the steps with a
    ``feature_distill_weight`` hold to the frozen ones (sequences the side branch has nothing to add to, such as
    opaque targets).
    """

    name: str
    kind: str
    root: str | None = None
    split: str | None = None
    weight: float = 1.0
    source: str | None = None
    options: dict[str, Any] = field(default_factory=dict)
    distill: bool = False

    @property
    def data_key(self) -> str:
        """The NAME of ``--data NAME=PATH`` that sets this dataset's root."""
        return self.source or self.name

    def __post_init__(self) -> None:
        if self.kind not in dataset_kinds():
            raise RecipeError(
                f"data.datasets[{self.name!r}].kind={self.kind!r} is unknown; choose one of {', '.join(dataset_kinds())}"
            )
        if self.weight < 0:
            raise RecipeError(f"data.datasets[{self.name!r}].weight must be >= 0, got {self.weight}")


@dataclass
class DataSpec:
    """Training data: datasets mixed by weight, frames of a sample within ``max_gap``, loader workers."""

    datasets: list[DatasetSpec] = field(default_factory=list)
    max_gap: int = 200
    num_workers: int = 4

    def __post_init__(self) -> None:
        names = [d.name for d in self.datasets]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise RecipeError(f"data.datasets: names {duplicates} appear twice; give each dataset its own name")
        if self.max_gap < 0 or self.num_workers < 0:
            raise RecipeError("data.max_gap and data.num_workers must be >= 0")


@dataclass(kw_only=True)
class StepSpec(RunSettings):
    """One training step. ``side_only`` is step 1 (side features stand in for the main ones);
    ``finetune`` names tracker modules (dotted paths) trained end to end at ``finetune_lr``;
    ``anchor_weight`` adds that weight times the cosine distance between the adapter's output and the
    frozen features it replaces (0, the paper's recipe: no such term); ``distill_weight`` adds that weight
    times the distance of the fused tracker's head outputs to the frozen tracker's on the samples of the
    datasets marked ``distill`` (0: none; the objective's ``distillation``); ``feature_distill_weight`` adds that
    weight times the anchor's cosine distance on those samples' images only, so the adapter is held to the frozen
    features where the side branch has nothing to add and free elsewhere (0: none). ``scheduler`` is a
    :class:`~.run.Schedule` kind that steps per epoch (``lr_step`` / ``lr_gamma`` for ``step``)."""

    name: str
    side_only: bool = False
    epochs: int = 25
    samples_per_epoch: int = 4000
    batch_size: int = 18
    lr: float = 1e-4
    scheduler: str = "constant"
    lr_step: int = 10
    lr_gamma: float = 0.2
    grad_clip: float | None = None
    finetune: list[str] = field(default_factory=list)
    finetune_lr: float = 1e-5
    anchor_weight: float = 0.0
    distill_weight: float = 0.0
    feature_distill_weight: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        where = f"steps[{self.name!r}]"
        for key in ("samples_per_epoch", "lr_step"):
            if getattr(self, key) < 1:
                raise RecipeError(f"{where}.{key} must be >= 1, got {getattr(self, key)}")
        if self.samples_per_epoch < self.batch_size:
            raise RecipeError(
                f"{where}.samples_per_epoch ({self.samples_per_epoch}) is smaller than batch_size ({self.batch_size})"
            )
        if self.finetune_lr <= 0:
            raise RecipeError(f"{where}: finetune_lr must be > 0")
        if self.scheduler not in SCHEDULERS:
            raise RecipeError(f"{where}.scheduler={self.scheduler!r} is unknown; choose one of {SCHEDULERS}")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise RecipeError(f"{where}.grad_clip must be > 0 (or left out), got {self.grad_clip}")
        if not self.anchor_weight >= 0:
            raise RecipeError(f"{where}.anchor_weight must be >= 0 (0: no anchoring), got {self.anchor_weight}")
        if not self.distill_weight >= 0:
            raise RecipeError(f"{where}.distill_weight must be >= 0 (0: no distillation), got {self.distill_weight}")
        if not self.feature_distill_weight >= 0:
            raise RecipeError(
                f"{where}.feature_distill_weight must be >= 0 (0: no distillation), got {self.feature_distill_weight}"
            )

    def invalid(self, message: str) -> RecipeError:
        return RecipeError(f"steps[{self.name!r}].{message}")

    def schedule(self) -> Schedule:
        """The step's learning-rate schedule."""
        return Schedule(self.scheduler, step_size=self.lr_step, gamma=self.lr_gamma)


def paper_steps() -> list[StepSpec]:
    """TOTEM's two steps: side features alone, then both streams."""
    return [StepSpec(name="side-only", side_only=True), StepSpec(name="fused")]


@dataclass
class Recipe:
    """A whole training run; ``adapter`` holds :class:`~fusion_adapter.AdapterConfig` options
    (``main_dim`` and ``side_dims`` are taken from the tracker and side branch when left out)."""

    name: str
    tracker: ModelSpec
    side: ModelSpec
    data: DataSpec
    description: str = ""
    seed: int = 0
    adapter: dict[str, Any] = field(default_factory=dict)
    #: fields of the tracker binding's objective to replace (a dataclass), e.g. ATOM's classifier_weight
    objective: dict[str, Any] = field(default_factory=dict)
    augment: Augmentation = field(default_factory=Augmentation)
    steps: list[StepSpec] = field(default_factory=paper_steps)
    #: what the adapter and side branch train in: fp32 (default) | bf16 | fp16 | auto (bf16 where fast)
    precision: str = "fp32"
    #: the whole step under autocast in ``precision``, the frozen tracker too (faster; its features then bf16)
    autocast_tracker: bool = False
    device: str = "auto"
    #: train although the data's second sensor (modality, preparation) is not the one the side branches read
    allow_sensor_mismatch: bool = False
    keep_checkpoints: int = 2
    tensorboard: bool = False
    log_every: int = 1

    def __post_init__(self) -> None:
        try:
            self.precision = check_precision(self.precision)
        except PrecisionError:
            raise RecipeError(f"precision={self.precision!r} is unknown; choose one of {PRECISIONS}") from None
        if not self.steps:
            raise RecipeError("a recipe needs at least one [[steps]] table (or none at all for the paper's two steps)")
        names = [s.name for s in self.steps]
        if len(set(names)) != len(names):
            raise RecipeError(f"step names must be unique, got {names}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise RecipeError(
                f"device={self.device!r} is unknown; choose 'auto', 'cpu' or 'cuda' (torchrun picks the GPU)"
            )
        if self.keep_checkpoints < 1 or self.log_every < 1:
            raise RecipeError("keep_checkpoints and log_every must be >= 1")
        valid = {f.name for f in fields(AdapterConfig)} - {"side_only", "version"}
        unknown = sorted(set(self.adapter) - valid)
        if unknown:
            raise RecipeError(_unknown_message("adapter", unknown[0], sorted(valid)))

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON/TOML ready): what adapter.json records and what a resumed run must match."""
        data = asdict(self)
        data["augment"]["blur_sigma"] = list(self.augment.blur_sigma)
        return _drop_none(data)

    def adapter_config(self, binding: TrackerBinding, side_dims: tuple[int, ...]) -> AdapterConfig:
        """The adapter's config, checked against the tracker's and side branch's feature sizes; its output
        normalisation defaults to the one of the features it replaces (``binding.adapter_defaults()``)."""
        defaults = binding.adapter_defaults()
        main_dim = defaults.pop("main_dim")
        options = dict(self.adapter)
        options.setdefault("out_norm", defaults.pop("out_norm"))
        if options["out_norm"] == "l2" and binding.feature_norm == "l2":
            options.setdefault("out_norm_scale", defaults["out_norm_scale"])
        for key, actual, source in (
            ("main_dim", main_dim, f"tracker {self.tracker.name!r}"),
            ("side_dims", tuple(side_dims), f"side branch {self.side.name!r}"),
        ):
            given = options.pop(key, None)
            if given is not None and (tuple(given) if key == "side_dims" else given) != actual:
                raise RecipeError(
                    f"adapter.{key}={given!r} but the {source} gives {actual!r}; remove adapter.{key} from the "
                    "recipe (it is inferred) or pick a tracker/side branch with those features"
                )
        try:
            return AdapterConfig(main_dim=main_dim, side_dims=tuple(side_dims), **options)
        except (TypeError, ValueError) as exc:
            raise RecipeError(f"adapter options: {exc}") from None


def _drop_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_drop_none(v) for v in value]
    return value


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _unknown_message(where: str, key: str, valid: list[str]) -> str:
    close = difflib.get_close_matches(key, valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    table = f"[{where}]" if where else "the top level"
    return f"unknown recipe key {_join(where, key)}{hint}; valid keys of {table}: {', '.join(valid)}"


def _build(cls: type, data: Any, where: str) -> Any:
    """A dataclass from a TOML table, refusing unknown keys and wrong value types."""
    if not isinstance(data, dict):
        raise RecipeError(f"[{where or 'recipe'}] must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    valid = [f.name for f in fields(cls)]
    for key in data:
        if key not in valid:
            raise RecipeError(_unknown_message(where, key, valid))
    values = {}
    for f in fields(cls):
        if f.name in data:
            values[f.name] = _convert(hints[f.name], data[f.name], _join(where, f.name))
        elif f.default is MISSING and f.default_factory is MISSING:
            raise RecipeError(f"recipe key {_join(where, f.name)} is required")
    try:
        return cls(**values)
    except RecipeError:
        raise
    except (TypeError, ValueError) as exc:
        raise RecipeError(f"[{where or 'recipe'}]: {exc}") from None


def _convert(hint: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        return _convert(options[0], value, where)
    if is_dataclass(hint):
        return _build(hint, value, where)
    if origin is list:
        if not isinstance(value, list):
            raise RecipeError(f"{where} must be a list, got {value!r}")
        if is_dataclass(args[0]):
            return [_build(args[0], v, f"{where}[{i}]") for i, v in enumerate(value)]
        return [_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is tuple:
        if not isinstance(value, list) or len(value) != len(args):
            raise RecipeError(f"{where} must be a list of {len(args)} values, got {value!r}")
        return tuple(_convert(a, v, where) for a, v in zip(args, value, strict=True))
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise RecipeError(f"{where} must be a table, got {value!r}")
        return dict(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise RecipeError(f"{where} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise RecipeError(f"{where} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RecipeError(f"{where} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise RecipeError(f"{where} must be a string, got {value!r}")
        return value
    return value


def recipe_from_dict(data: dict[str, Any], data_roots: dict[str, str] | None = None) -> Recipe:
    """A validated recipe from parsed TOML; ``data_roots`` (dataset name -> path) override the file's roots."""
    recipe = _build(Recipe, data, "")
    roots = dict(data_roots or {})
    keys = sorted({d.data_key for d in recipe.data.datasets})
    unknown = sorted(set(roots) - set(keys))
    if unknown:
        raise RecipeError(
            f"--data names {unknown} match no dataset of recipe {recipe.name!r}; its datasets are {keys or 'none'}"
        )
    for dataset in recipe.data.datasets:
        if dataset.data_key in roots:
            dataset.root = os.fspath(roots[dataset.data_key])
    return recipe


#: Keys a recipe does not take from its ``base``.
_OWN_KEYS = ("name", "description")


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise RecipeError(f"{path} is not valid TOML: {exc}") from None


def _merged(base: dict[str, Any], own: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``own``'s keys in place: tables merge key by key, everything else is replaced whole."""
    merged = dict(base)
    for key, value in own.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merged(merged[key], value)
        else:
            merged[key] = value
    return merged


def read_recipe_file(path: Path, _chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A recipe file's TOML with its ``base`` chain resolved (see the module docstring)."""
    path = path.resolve()
    if path in _chain:
        cycle = " -> ".join(p.name for p in (*_chain, path))
        raise RecipeError(f"recipe bases form a cycle: {cycle}; one of them must not name the other as base")
    data = _read_toml(path)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise RecipeError(f"{path}: base must be a recipe name or a path (a string), got {base!r}")
    inherited = {k: v for k, v in read_recipe_file(recipe_path(base, relative_to=path), (*_chain, path)).items()
                 if k not in _OWN_KEYS}  # fmt: skip
    return _merged(inherited, data)


def load_recipe(recipe: str | os.PathLike, data_roots: dict[str, str] | None = None) -> Recipe:
    """Read and validate a recipe: a bundled one by name, or a TOML file by path (see the module docstring)."""
    path = recipe_path(recipe)
    try:
        return recipe_from_dict(read_recipe_file(path), data_roots)
    except RecipeError as exc:
        raise RecipeError(f"{path}: {exc}") from None


def check_data_roots(recipe: Recipe) -> None:
    """Refuse datasets without a root or whose root does not exist, naming the ``--data`` fix."""
    for dataset in recipe.data.datasets:
        if dataset.weight == 0:
            continue
        if not dataset.root:
            raise RecipeError(
                f"dataset {dataset.name!r} ({dataset.kind}) has no root; pass --data {dataset.data_key}=PATH "
                "or set its root in the recipe"
            )
        if not Path(dataset.root).exists():
            raise MissingFileError(
                f"dataset {dataset.name!r}: root {dataset.root} does not exist; pass --data {dataset.data_key}=PATH "
                "with the folder that holds it"
            )
