"""ONNX export of fusion adapters and of a tracker's fused feature path, with onnxruntime parity checks.

``export_onnx(adapter, path)`` writes the adapter alone: inputs ``main`` (B, C, h, w) and ``side0``,
``side1``, ... (B, C_k, h_k, w_k), output ``fused`` (B, C, h, w), batch and spatial sizes dynamic
(side maps are resampled to the main grid inside the graph). ``FusedFeaturePath`` bakes a network's
backbone -> head feature module -> adapter into one explicit module that calls the modules'
``forward`` directly, so the hooks of an attached model are never traced or exported.

Both write to a temporary file beside the target, check it there and only then rename it into place:
an export that fails (the exporter, the parity check, a full disk) leaves a previous file untouched.

``export_onnx(..., precision="fp16")`` stores the weights and computes in float16 behind float32 inputs and
output (onnxruntime's CPU provider runs float16 Gemm, LayerNorm and Softmax); bfloat16 is refused, because
onnxruntime's CPU provider has no bfloat16 kernels for them (``NOT_IMPLEMENTED`` for Gemm in 1.32).
"""

from __future__ import annotations

import contextlib
import copy
import io
import logging
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import kornia
import numpy as np
import torch
from torch import nn

from .adapter import FeatureFusionAdapter
from .branch import aux_channels_of, declared_side_dims, run_sides
from .errors import FusionAdapterError
from .fileio import atomic_output
from .precision import check_precision
from .registry import TrackerBinding, resolve_binding
from .spec import (
    HookSpec,
    call_with_input,
    check_input,
    fused_entry,
    resolve_submodule,
    select_entry,
    select_output,
)

MAIN_INPUT = "main"
IMAGES_INPUT = "images"
OUTPUT_NAME = "fused"
DEFAULT_ATOL = 1e-4
#: The parity tolerance of each export precision (fused features are L2-normalised to about 0.06 per value).
PRECISION_ATOL = {"fp32": DEFAULT_ATOL, "fp16": 2e-3}
EXPORT_PRECISIONS = tuple(PRECISION_ATOL)


class ExportError(FusionAdapterError, RuntimeError):
    """The ONNX exporter could not trace the module."""


class ParityError(FusionAdapterError, AssertionError):
    """An exported file computes something else than the PyTorch module it came from."""


def side_input_names(count: int) -> list[str]:
    """ONNX input names of the side maps: side0, side1, ..."""
    return [f"side{k}" for k in range(count)]


def _resample_to(side: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return kornia.geometry.transform.resize(side, like.shape[-2:], interpolation="bilinear", align_corners=False)


class AdapterGraph(nn.Module):
    """The adapter with positional inputs ``(main, side0, side1, ...)``, each side resampled to main's grid.

    Resampling in the graph (bilinear, as the adapter does) lets every side map keep its own dynamic size;
    resampling to the same size is the identity.
    """

    def __init__(self, adapter: FeatureFusionAdapter) -> None:
        super().__init__()
        self.adapter = adapter

    def forward(self, main: torch.Tensor, *sides: torch.Tensor) -> torch.Tensor:
        """main (B, C, h, w) and side maps -> fused (B, C, h, w)."""
        return self.adapter(main, [_resample_to(side, main) for side in sides])


class FusedFeaturePath(nn.Module):
    """images -> backbone -> head feature module -> adapter, as one explicit module (no hooks).

    ``spec`` (a HookSpec, or a tracker name / binding) names the backbone (``image_module``) and the
    feature module whose output is fused. ``backbone_key`` selects the backbone output entry the feature
    module takes (needed when the backbone returns several layers). With ``sides`` (torch side branches)
    the module takes only images; without, it takes ``(images, side0, side1, ...)`` so that side features
    from elsewhere (an ONNX side model) can be fed in.

    A one-stream backbone takes more than the images the side branches see (OSTrack's ``backbone(z=template,
    x=search, ce_template_mask=...)``, ``image_input="x"``): ``backbone_inputs`` names its other inputs, which the
    module then takes after the images, ``(images, z, ce_template_mask, side0, ...)``, and passes by keyword. With
    ``HookSpec.feature_tokens`` the output is the token sequence the head reads, the map's tokens fused.
    """

    def __init__(
        self,
        network: nn.Module,
        adapter: FeatureFusionAdapter,
        spec: HookSpec | str | TrackerBinding,
        *,
        sides: nn.Module | Sequence[nn.Module] | None = None,
        backbone_key: str | int | None = None,
        backbone_inputs: Sequence[str] = (),
    ) -> None:
        super().__init__()
        if not isinstance(spec, HookSpec):
            spec = resolve_binding(spec).hook_spec
        self.spec = spec
        self.backbone = resolve_submodule(network, spec.image_module, "HookSpec.image_module")
        check_input(self.backbone, spec.image_input, spec.image_module)
        self.backbone_inputs = tuple(backbone_inputs)
        for name in self.backbone_inputs:
            if not isinstance(name, str) or name == spec.image_input:
                raise FusionAdapterError(
                    f"backbone_inputs names the backbone's other inputs by parameter name; got {name!r}"
                )
            check_input(self.backbone, name, spec.image_module)
        same = spec.feature_module == spec.image_module
        self.feature_module = (
            None if same else resolve_submodule(network, spec.feature_module, "HookSpec.feature_module")
        )
        self.backbone_key = backbone_key
        self.adapter = adapter
        branches = [] if sides is None else ([sides] if isinstance(sides, nn.Module) else list(sides))
        declared = declared_side_dims(branches) if branches else None
        if declared is not None and declared != adapter.config.side_dims:
            raise FusionAdapterError(
                f"the side branches give channels {declared} but the adapter expects "
                f"{adapter.config.side_dims}; pass the branches the adapter was trained with"
            )
        self.sides = nn.ModuleList(branches)
        self.aux_channels = aux_channels_of(branches) if branches else 0

    @classmethod
    def from_fused(
        cls, fused: nn.Module, *, backbone_key: str | int | None = None, backbone_inputs: Sequence[str] = ()
    ) -> FusedFeaturePath:
        """The fused path of an attached model (``fa.attach``'s FusedModel): its net, adapter, sides, spec."""
        for name in ("net", "adapter", "side", "spec"):
            if not hasattr(fused, name):
                raise TypeError(f"from_fused takes the FusedModel returned by fa.attach, got {type(fused).__name__}")
        return cls(
            fused.net, fused.adapter, fused.spec, sides=list(fused.side), backbone_key=backbone_key,
            backbone_inputs=backbone_inputs,
        )  # fmt: skip

    @property
    def num_side_inputs(self) -> int:
        """Side maps the forward takes after the images (0 when the side branches are inside)."""
        return 0 if len(self.sides) else len(self.adapter.config.side_dims)

    def _feature_output(self, images: torch.Tensor, inputs: Sequence[torch.Tensor]) -> Any:
        """The feature module's output for RGB ``images`` and the backbone's other ``inputs`` (hooks bypassed)."""
        others = dict(zip(self.backbone_inputs, inputs))
        backbone_out = call_with_input(self.backbone, self.spec.image_input, images, others)
        if self.feature_module is None:
            return backbone_out
        head_in = select_entry(backbone_out, self.backbone_key, f"output of {self.spec.image_module!r}", "backbone_key")
        return self.feature_module.forward(head_in)

    def main_features(self, images: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
        """The unfused (B, C, h, w) features the tracker's head would see (hooks bypassed)."""
        return select_output(self._feature_output(images, inputs), self.spec)

    def forward(self, images: torch.Tensor, *rest: torch.Tensor) -> torch.Tensor:
        """Tracker images (B, 3 + aux channels, H, W), the backbone's other inputs (``backbone_inputs``) and side
        maps (when the branches are not inside) -> fused features (the token sequence with ``feature_tokens``);
        the aux channels of stacked images go to the branches that read them, as in fa.attach."""
        count = len(self.backbone_inputs)
        inputs, side_features = rest[:count], rest[count:]
        if len(inputs) != count or len(side_features) != self.num_side_inputs:
            raise FusionAdapterError(
                f"FusedFeaturePath takes images, {count} backbone input(s) {list(self.backbone_inputs)} and "
                f"{self.num_side_inputs} side map(s), got {len(rest)} tensor(s) after the images"
            )
        aux = images[:, 3:] if self.aux_channels else None
        images = images[:, :3] if self.aux_channels else images
        output = self._feature_output(images, inputs)
        main = select_output(output, self.spec)
        sides = run_sides(list(self.sides), images, aux) if len(self.sides) else list(side_features)
        return fused_entry(output, self.spec, self.adapter(main, [_resample_to(side, main) for side in sides]))


def _example_inputs(
    module: nn.Module, shapes: Sequence[Sequence[int]], seed: int = 0
) -> tuple[torch.Tensor, ...]:
    generator = torch.Generator().manual_seed(seed)
    reference = next((p for p in module.parameters()), None)
    device = reference.device if reference is not None else torch.device("cpu")
    return tuple(torch.randn(*shape, generator=generator).to(device) for shape in shapes)


@contextlib.contextmanager
def _eval_mode(module: nn.Module):
    modes = {m: m.training for m in module.modules()}
    module.eval()
    try:
        yield
    finally:
        for m, mode in modes.items():
            m.training = mode


def _export(
    module: nn.Module,
    inputs: tuple[torch.Tensor, ...],
    path: Path,
    input_names: list[str],
    dynamic_shapes: dict[str, dict[int, Any]],
    opset: int | None,
    verbose: bool,
) -> None:
    """torch.onnx.export (torch.export-based) of ``module(first, *rest)`` with per-input dynamic axes."""
    sink = io.StringIO()
    redirect = contextlib.nullcontext() if verbose else contextlib.redirect_stdout(sink)
    # torch.export wants the shapes nested like the arguments: (first, (rest...)) for forward(first, *rest).
    rest = tuple(dynamic_shapes[name] for name in input_names[1:])
    structure = (dynamic_shapes[input_names[0]], rest) if rest else (dynamic_shapes[input_names[0]],)
    exporter_log = logging.getLogger("torch.onnx")
    level = exporter_log.level
    with _eval_mode(module), torch.no_grad(), redirect, warnings.catch_warnings():
        if not verbose:
            warnings.simplefilter("ignore")
            exporter_log.setLevel(logging.ERROR)
        try:
            program = torch.onnx.export(
                module,
                inputs,
                input_names=input_names,
                output_names=[OUTPUT_NAME],
                dynamic_shapes=structure,
                opset_version=opset,
                dynamo=True,
                verbose=verbose,
            )
        except Exception as exc:
            raise ExportError(
                f"ONNX export of {type(module).__name__} failed: {type(exc).__name__}: {exc}\n{sink.getvalue()[-2000:]}"
            ) from exc
        finally:
            exporter_log.setLevel(level)
        program.save(str(path), external_data=False)


def export_onnx(
    adapter: FeatureFusionAdapter,
    path: str | Path,
    *,
    feature_size: tuple[int, int] = (18, 18),
    batch: int = 2,
    opset: int | None = None,
    check: bool = True,
    atol: float | None = None,
    verbose: bool = False,
    precision: str = "fp32",
) -> Path:
    """Write ``adapter`` as ONNX (inputs main, side0.., output fused; dynamic batch and spatial size).

    ``feature_size``/``batch`` shape the example inputs the graph is traced with; ``check`` runs the
    file in onnxruntime at two input sizes and raises if it differs from PyTorch (the adapter in the same
    precision) by more than ``atol`` (default: 1e-4 for fp32, 2e-3 for fp16). ``precision`` is ``"fp32"`` or
    ``"fp16"`` (weights and compute; inputs and output stay float32); ``"auto"`` exports fp32, since the file
    runs on machines this one cannot see.
    """
    if not isinstance(adapter, FeatureFusionAdapter):
        raise TypeError(f"export_onnx exports a fa.FeatureFusionAdapter, got {type(adapter).__name__}")
    name = export_precision(precision)
    atol = PRECISION_ATOL[name] if atol is None else atol
    _check_sizes("feature_size", feature_size, "the feature-map height and width of the example inputs")
    _check_sizes("batch", (batch,), "the example batch size")
    path = Path(path)
    cfg = adapter.config
    names = [MAIN_INPUT, *side_input_names(len(cfg.side_dims))]
    height, width = feature_size
    graph = AdapterGraph(adapter if name == "fp32" else copy.deepcopy(adapter).half())
    shapes = [(batch, cfg.main_dim, height, width)] + [(batch, c, height, width) for c in cfg.side_dims]
    inputs = _example_inputs(graph, shapes)
    dim = torch.export.Dim
    dynamic: dict[str, dict[int, Any]] = {
        MAIN_INPUT: {0: dim("batch"), 2: dim("height"), 3: dim("width")},
    }
    for name in names[1:]:
        dynamic[name] = {0: dynamic[MAIN_INPUT][0], 2: dim(f"{name}_height"), 3: dim(f"{name}_width")}
    with atomic_output(path) as staged:
        _export(graph, inputs, staged, names, dynamic, opset, verbose)
        if check:
            other = [(batch + 1, s[1], height + 3, width + 5) for s in shapes]
            for trial in (inputs, _example_inputs(graph, other, seed=1)):
                _checked(graph, staged, path, trial, atol)
    return path


def export_fused_path_onnx(
    path_module: FusedFeaturePath,
    path: str | Path,
    *,
    image_size: tuple[int, int] = (288, 288),
    batch: int = 1,
    side_shapes: Sequence[Sequence[int]] | None = None,
    backbone_inputs: Mapping[str, torch.Tensor] | None = None,
    opset: int | None = None,
    check: bool = True,
    atol: float = DEFAULT_ATOL,
    verbose: bool = False,
) -> Path:
    """Write a :class:`FusedFeaturePath` as ONNX: inputs images (+ the backbone's other inputs, side0..), output
    fused; dynamic batch.

    The spatial size is fixed to ``image_size`` (tracker crops have one size). ``side_shapes`` gives the
    (C, h, w) of each side map input when the side branches are not inside the module. ``backbone_inputs``
    gives an example tensor for each of the path's ``backbone_inputs`` (a one-stream tracker's template and CE
    mask, e.g. ``{"z": template, "ce_template_mask": mask}``); each becomes an ONNX input of that name, its first
    dimension dynamic when it is the batch.
    """
    _check_sizes("image_size", image_size, "the image height and width")
    _check_sizes("batch", (batch,), "the example batch size")
    path = Path(path)
    count = path_module.num_side_inputs
    if count and (side_shapes is None or len(side_shapes) != count):
        raise FusionAdapterError(
            f"this fused path takes {count} side map(s): pass side_shapes=[(C, h, w), ...] for them"
        )
    examples = dict(backbone_inputs or {})
    if set(examples) != set(path_module.backbone_inputs):
        raise FusionAdapterError(
            f"this fused path takes the backbone inputs {list(path_module.backbone_inputs)}: pass "
            f"backbone_inputs={{name: example tensor}} for exactly those (got {sorted(examples)})"
        )
    shapes = [(batch, 3 + path_module.aux_channels, *image_size)] + [(batch, *shape) for shape in (side_shapes or [])]
    images, *sides = _example_inputs(path_module, shapes)
    device = images.device
    extra = [examples[name].to(device) for name in path_module.backbone_inputs]
    inputs = (images, *extra, *sides)
    names = [IMAGES_INPUT, *path_module.backbone_inputs, *side_input_names(count)]
    batch_dim = torch.export.Dim("batch")
    dynamic = {name: {0: batch_dim} for name in names}
    for name, tensor in zip(path_module.backbone_inputs, extra):
        if tensor.dim() == 0 or tensor.shape[0] != batch:
            dynamic[name] = {}
    with atomic_output(path) as staged:
        _export(path_module, inputs, staged, names, dynamic, opset, verbose)
        if check:
            _checked(path_module, staged, path, inputs, atol)
    return path


def export_precision(precision: str) -> str:
    """The precision an export runs in: fp32 or fp16 (``auto`` is fp32); bf16 is refused, naming why."""
    name = check_precision(precision)
    if name == "bf16":
        raise ExportError(
            "precision='bf16' cannot be exported: onnxruntime's CPU provider has no bfloat16 kernels for the "
            "adapter's Gemm, LayerNorm and Softmax; export with precision 'fp16' or 'fp32' "
            f"(choose one of {EXPORT_PRECISIONS + ('auto',)})"
        )
    return "fp32" if name == "auto" else name


def _check_sizes(name: str, values: Sequence[int], what: str) -> None:
    """Refuse sizes that are not positive integers (a zero size would fail deep inside the exporter)."""
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in values):
        shown = values[0] if len(values) == 1 else tuple(values)
        raise FusionAdapterError(f"{name}={shown!r}: {what} must be positive integers (>= 1)")


def _checked(module: nn.Module, staged: Path, path: Path, inputs: Sequence[torch.Tensor], atol: float) -> None:
    """The parity check of the staged file, its error naming the file that was not written."""
    try:
        check_onnx_parity(module, staged, inputs, atol=atol)
    except ParityError as exc:
        kept = "the previous file there is unchanged" if path.exists() else "nothing was written"
        raise ParityError(
            f"{str(exc).replace(str(staged), str(path))}; {path} was not written ({kept}). Export with a larger "
            "atol if the difference is acceptable, or with check=False (--no-check) to skip the check"
        ) from None


def onnx_session(path: str | Path, device: str = "cpu") -> Any:
    """An onnxruntime session for ``path`` on the CPU, or on CUDA when asked for and available."""
    import onnxruntime as ort

    providers = ["CPUExecutionProvider"]
    if device.startswith("cuda") and "CUDAExecutionProvider" in ort.get_available_providers():
        providers.insert(0, "CUDAExecutionProvider")
    return ort.InferenceSession(str(path), providers=providers)


def run_onnx(session: Any, inputs: Sequence[torch.Tensor]) -> torch.Tensor:
    """Run an exported model on torch tensors (fed to its inputs in order: floating ones as float32, masks and
    indexes in their own dtype); returns the first output."""
    feeds = {}
    for spec, tensor in zip(session.get_inputs(), inputs):
        tensor = tensor.detach().cpu()
        feeds[spec.name] = np.ascontiguousarray((tensor.float() if tensor.is_floating_point() else tensor).numpy())
    return torch.from_numpy(session.run(None, feeds)[0])


def check_onnx_parity(
    module: nn.Module, path: str | Path, inputs: Sequence[torch.Tensor], *, atol: float = DEFAULT_ATOL
) -> float:
    """Largest |onnxruntime - PyTorch| of ``module`` on ``inputs``; raises :class:`ParityError` above ``atol``."""
    with _eval_mode(module), torch.no_grad():
        expected = module(*inputs).cpu()
    actual = run_onnx(onnx_session(path), inputs)
    if actual.shape != expected.shape:
        raise ParityError(f"ONNX output shape {tuple(actual.shape)} != PyTorch {tuple(expected.shape)} ({path})")
    error = float((actual - expected).abs().max())
    if not error <= atol:
        raise ParityError(f"ONNX output differs from PyTorch by {error:.3g} > {atol:g} ({path})")
    return error
