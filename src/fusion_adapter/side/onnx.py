"""The ``onnx`` side branch: any ONNX model (depth, thermal, camouflage, ...) run by onnxruntime.

The model's single input is an image batch (N, 3, H, W); its outputs are feature maps (N, C, h, w)
or single-channel maps (N, h, w). Names, shapes and dtypes are read from the model; channels and
strides that the model leaves symbolic are measured once with a probe run. Inside training and
tracking the branch is a frozen torch module: no parameters, tensors back on the input's device.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import FusionAdapterError, MissingFileError
from ..registry import register_side_branch
from .base import IMAGENET_MEAN, IMAGENET_STD, FeatureInfo, SideBranch

_ONNX_DTYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(double)": np.float64}
_DEFAULT_PROBE_SIZE = (256, 256)


def _providers(device: str) -> list[Any]:
    import onnxruntime as ort

    kind, _, index = device.partition(":")
    if kind == "cpu":
        return ["CPUExecutionProvider"]
    if kind != "cuda":
        raise FusionAdapterError(f"device must be 'cpu', 'cuda' or 'cuda:<index>', got {device!r}")
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        warnings.warn(
            "ONNX side branch: device='cuda' was asked for but this onnxruntime has no CUDAExecutionProvider "
            "(install onnxruntime-gpu); running on the CPU",
            RuntimeWarning,
            stacklevel=3,
        )
        return ["CPUExecutionProvider"]
    return [("CUDAExecutionProvider", {"device_id": int(index or 0)}), "CPUExecutionProvider"]


def _fixed(dim: Any) -> int | None:
    return dim if isinstance(dim, int) and dim > 0 else None


class OnnxSideBranch(SideBranch):
    """An ONNX model file as a frozen side branch, run by onnxruntime on the input's numpy copy.

    ``outputs``: which model outputs to return (default all); ``channels``/``stride`` override what is
    read or probed. ``resize``: when the model has a fixed input size, resize images to it with kornia
    (``False`` makes a size mismatch an error). ``mean``/``std``: the normalisation the model expects
    on [0, 1] RGB (use ``mean=(0, 0, 0), std=(1/255,) * 3`` for 0..255 input). ``device``: 'cpu'
    (default) or 'cuda[:i]' (used when onnxruntime has the CUDA provider).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        outputs: Sequence[str] | None = None,
        channels: int | Sequence[int] | None = None,
        stride: int | Sequence[int] | None = None,
        resize: bool = True,
        device: str = "cpu",
        tracker_mean: Sequence[float] = IMAGENET_MEAN,
        tracker_std: Sequence[float] = IMAGENET_STD,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
    ) -> None:
        path = Path(path)
        if not path.is_file():
            raise MissingFileError(f"ONNX side branch: model file {str(path)!r} does not exist")
        self.path = path
        self.device_name = device
        session = self._open()
        inputs = session.get_inputs()
        if len(inputs) != 1:
            raise FusionAdapterError(
                f"ONNX side branch {path.name}: the model has {len(inputs)} inputs "
                f"({', '.join(i.name for i in inputs)}); it must take exactly one image batch (N, 3, H, W)"
            )
        model_input = inputs[0]
        shape = list(model_input.shape)
        if len(shape) != 4:
            raise FusionAdapterError(
                f"ONNX side branch {path.name}: input {model_input.name!r} has shape {shape}; expected (N, 3, H, W)"
            )
        if _fixed(shape[1]) not in (None, 3):
            raise FusionAdapterError(
                f"ONNX side branch {path.name}: the model takes {shape[1]}-channel input but tracker images are RGB "
                "(3 channels); export the model for 3-channel input, or wrap a conversion with the 'module' branch"
            )
        if model_input.type not in _ONNX_DTYPES:
            raise FusionAdapterError(f"ONNX side branch {path.name}: unsupported input type {model_input.type}")
        self.input_name = model_input.name
        self.input_dtype = _ONNX_DTYPES[model_input.type]
        self.fixed_batch = _fixed(shape[0])
        fixed_size = (_fixed(shape[2]), _fixed(shape[3]))
        self.model_size = fixed_size if None not in fixed_size else None
        available = {o.name: o for o in session.get_outputs()}
        names = list(available) if outputs is None else list(outputs)
        for name in names:
            if name not in available:
                raise FusionAdapterError(
                    f"ONNX side branch {path.name}: no output {name!r}; the model has {list(available)}"
                )
            if len(available[name].shape) not in (3, 4):
                raise FusionAdapterError(
                    f"ONNX side branch {path.name}: output {name!r} has shape {available[name].shape}; "
                    "feature outputs are (N, C, h, w) or (N, h, w)"
                )
        self.output_names = names
        infos = self._feature_infos(session, [available[n] for n in names], channels, stride)
        super().__init__(
            infos,
            tracker_mean=tracker_mean,
            tracker_std=tracker_std,
            mean=mean,
            std=std,
            input_size=self.model_size if resize else None,
        )
        self._session = session
        self.freeze()

    def _open(self) -> Any:
        import onnxruntime as ort

        return ort.InferenceSession(str(self.path), providers=_providers(self.device_name))

    def _feature_infos(
        self, session: Any, outputs: list[Any], channels: Any, stride: Any
    ) -> list[FeatureInfo]:
        count = len(outputs)
        channel_list = [channels] * count if isinstance(channels, int) or channels is None else list(channels)
        stride_list = [stride] * count if isinstance(stride, int) or stride is None else list(stride)
        if len(channel_list) != count or len(stride_list) != count:
            raise FusionAdapterError(
                f"ONNX side branch {self.path.name}: give one channels/stride value per output ({count})"
            )
        for index, output in enumerate(outputs):
            shape = list(output.shape)
            if channel_list[index] is None:
                channel_list[index] = 1 if len(shape) == 3 else _fixed(shape[1])
            if stride_list[index] is None and self.model_size is not None and _fixed(shape[-2]):
                stride_list[index] = max(1, round(self.model_size[0] / shape[-2]))
        if None in channel_list or None in stride_list:
            probe = self.model_size or _DEFAULT_PROBE_SIZE
            feed = np.zeros((self.fixed_batch or 1, 3, *probe), dtype=self.input_dtype)
            results = session.run(self.output_names, {self.input_name: feed})
            for index, result in enumerate(results):
                if channel_list[index] is None:
                    channel_list[index] = 1 if result.ndim == 3 else int(result.shape[1])
                if stride_list[index] is None:
                    stride_list[index] = max(1, round(probe[0] / result.shape[-2]))
        return [FeatureInfo(int(c), int(s), n) for c, s, n in zip(channel_list, stride_list, self.output_names)]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_session"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._session = self._open()

    def forward_features(self, x: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        if self.model_size is not None and tuple(x.shape[-2:]) != self.model_size:
            raise FusionAdapterError(
                f"ONNX side branch {self.path.name}: the model takes {self.model_size[0]}x{self.model_size[1]} images, "
                f"got {x.shape[-2]}x{x.shape[-1]}; create the branch with resize=True, or export the model with "
                "dynamic height and width"
            )
        array = x.detach().to("cpu", torch.float32).numpy().astype(self.input_dtype, copy=False)
        if self.fixed_batch is not None and array.shape[0] != self.fixed_batch:
            if self.fixed_batch != 1:
                raise FusionAdapterError(
                    f"ONNX side branch {self.path.name}: the model's batch size is fixed to {self.fixed_batch}, "
                    f"got {array.shape[0]}; export it with a dynamic (or unit) batch dimension"
                )
            runs = [self._session.run(self.output_names, {self.input_name: array[i : i + 1]}) for i in range(len(array))]
            results = [np.concatenate([run[k] for run in runs]) for k in range(len(self.output_names))]
        else:
            results = self._session.run(self.output_names, {self.input_name: np.ascontiguousarray(array)})
        maps = []
        for result in results:
            tensor = torch.from_numpy(np.ascontiguousarray(result)).to(device=x.device, dtype=x.dtype)
            maps.append(tensor.unsqueeze(1) if tensor.dim() == 3 else tensor)
        return maps[0] if len(maps) == 1 else maps

    def extra_repr(self) -> str:
        return f"path={str(self.path)!r}, outputs={self.output_names}, device={self.device_name!r}"


@register_side_branch("onnx")
def onnx_branch(path: str | Path, **kwargs: Any) -> OnnxSideBranch:
    """An ONNX model file as a side branch: ``create('onnx', path='depth.onnx', device='cpu')``."""
    return OnnxSideBranch(path, **kwargs)
