"""Reduced precision in one place: the setting, what the hardware runs fast, autocast and low-precision weights.

A precision is one of :data:`PRECISIONS`: ``"fp32"`` (the default everywhere, so results reproduce across
machines), ``"bf16"``, ``"fp16"`` or ``"auto"``, which picks bfloat16 where the device runs it fast (CUDA with
bf16 support; CPUs with AMX-BF16 or AVX512-BF16) and float32 elsewhere. :func:`resolve` turns a setting
into a :class:`Precision` for a device, logs what ``"auto"`` picked and warns once when a reduced precision
is asked of a device that runs it slower than float32. What computes in it is decided by the caller
(``fa.attach`` runs the adapter and side branches in it and hands features back in the tracker's dtype).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import logging
import os
import platform
import threading
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass

import torch
from torch import nn

from .errors import FusionAdapterError
from .nn.linear import fused_bf16_available

logger = logging.getLogger("fusion_adapter")

PRECISIONS: tuple[str, ...] = ("auto", "fp32", "bf16", "fp16")
DTYPES: dict[str, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
#: Accepted spellings of each precision (torch dtype names and what results records hold).
ALIASES: dict[str, str] = {"float32": "fp32", "bfloat16": "bf16", "float16": "fp16", "half": "fp16"}
#: CPU flags (Linux /proc/cpuinfo) that make each reduced precision faster than float32 in oneDNN.
CPU_FAST_FLAGS: dict[str, tuple[str, ...]] = {"bf16": ("amx_bf16", "avx512_bf16"), "fp16": ("amx_fp16",)}


class PrecisionError(FusionAdapterError):
    """An unknown precision setting."""


class PrecisionWarning(UserWarning):
    """A reduced precision was asked of a device that runs it slower than float32."""


def check_precision(value: object, where: str = "precision") -> str:
    """The canonical name of a precision setting (``"fp32"``, ...); unknown values raise naming the choices."""
    if isinstance(value, torch.dtype):
        value = str(value).removeprefix("torch.")
    if isinstance(value, str):
        name = ALIASES.get(value.strip().lower(), value.strip().lower())
        if name in PRECISIONS:
            return name
    raise PrecisionError(f"{where}={value!r} is unknown; choose one of {', '.join(map(repr, PRECISIONS))}")


@dataclass(frozen=True)
class Precision:
    """A resolved precision: ``name`` (fp32/bf16/fp16) on ``device_type``, what was asked and why it was picked."""

    name: str
    device_type: str = "cpu"
    requested: str = "fp32"
    reason: str = ""

    @property
    def dtype(self) -> torch.dtype:
        """The torch dtype computations run in."""
        return DTYPES[self.name]

    @property
    def reduced(self) -> bool:
        """True for bf16 and fp16 (anything that is not float32)."""
        return self.name != "fp32"

    @property
    def dtype_name(self) -> str:
        """``"float32"``, ``"bfloat16"`` or ``"float16"``: what results records and logs show."""
        return str(self.dtype).removeprefix("torch.")

    def describe(self) -> str:
        """One line for logs: the precision, and for ``auto`` what it was picked from."""
        if self.requested == "auto":
            return f"{self.name} (auto: {self.reason})"
        return self.name + (f" ({self.reason})" if self.reason else "")

    def autocast(self, enabled: bool = True) -> contextlib.AbstractContextManager:
        """``torch.autocast`` in this precision on its device type; a no-op context for fp32."""
        return autocast(self, enabled)


FP32 = Precision("fp32")


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags, read once (Linux /proc/cpuinfo; empty where it is not available)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as handle:
            for line in handle:
                if line.startswith(("flags", "Features")):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


@functools.cache
def cpu_fast(name: str) -> tuple[bool, str]:
    """Whether this CPU runs ``name`` (bf16/fp16) faster than float32, and what that was read from; detected once.

    torch's own report (``torch.backends.cpu.get_cpu_capability()``) names the vector ISA (e.g. AVX512)
    but not whether bf16 is native, so the CPU flags decide, and for bf16 oneDNN must also be able to run it
    (:func:`~fusion_adapter.nn.linear.fused_bf16_available`: not under an ``ONEDNN_MAX_CPU_ISA`` cap below
    the flags); ``FUSION_ADAPTER_CPU_FAST`` (a comma list of precisions, or ``none``) overrides the detection
    for machines whose flags are hidden.
    """
    capability = torch.backends.cpu.get_cpu_capability()
    override = os.environ.get("FUSION_ADAPTER_CPU_FAST")
    if override is not None:
        chosen = {check_precision(p, "FUSION_ADAPTER_CPU_FAST") for p in override.split(",") if p.strip() != "none"}
        return name in chosen, f"FUSION_ADAPTER_CPU_FAST={override}"
    found = [flag for flag in CPU_FAST_FLAGS.get(name, ()) if flag in cpu_flags()]
    usable = bool(found) and torch.backends.mkldnn.is_available()
    where = f"{platform.machine() or 'CPU'}, torch capability {capability}"
    if usable and name == "bf16" and not fused_bf16_available():
        return False, f"CPU has {'/'.join(found)} but oneDNN cannot run bf16 here, e.g. under ONEDNN_MAX_CPU_ISA ({where})"
    if usable:
        return True, f"CPU has {'/'.join(found)} ({where})"
    return False, f"CPU lacks {' and '.join(CPU_FAST_FLAGS.get(name, ('native ' + name,)))} ({where})"


def device_fast(name: str, device: torch.device | str) -> tuple[bool, str]:
    """Whether ``device`` runs precision ``name`` faster than float32, and why (fp32 always counts as fast)."""
    device = torch.device(device)
    if name == "fp32":
        return True, "float32"
    if device.type == "cuda":
        if not torch.cuda.is_available():
            return False, "CUDA is not available"
        if name == "bf16":
            supported = torch.cuda.is_bf16_supported(including_emulation=False)
            return supported, "CUDA bf16 support" if supported else "this GPU has no native bf16"
        return True, "CUDA fp16"
    if device.type == "cpu":
        return cpu_fast(name)
    return False, f"no fast {name} known for device type {device.type!r}"


_WARNED: set[tuple[str, str]] = set()


def resolve(precision: str | Precision, device: torch.device | str = "cpu") -> Precision:
    """The :class:`Precision` a setting means on ``device``: ``auto`` becomes bf16 where it is fast, else fp32.

    Asking bf16/fp16 of a device that runs it slower than fp32 warns once per process (and proceeds).
    """
    device_type = torch.device(device).type
    if isinstance(precision, Precision):
        if precision.device_type == device_type:
            return precision
        precision = precision.requested
    requested = check_precision(precision)
    if requested == "auto":
        fast, reason = device_fast("bf16", device)
        chosen = Precision("bf16" if fast else "fp32", device_type, "auto", reason)
        logger.info("precision auto on %s: %s", device_type, chosen.describe())
        return chosen
    if requested != "fp32":
        fast, reason = device_fast(requested, device)
        if not fast and (requested, device_type) not in _WARNED:
            _WARNED.add((requested, device_type))
            message = (
                f"precision {requested!r} on {device_type}: {reason}, so it runs slower than fp32 here; "
                "use precision='auto' (picks fp32 on this machine) or 'fp32'"
            )
            logger.warning(message)
            warnings.warn(message, PrecisionWarning, stacklevel=2)
        return Precision(requested, device_type, requested, "" if fast else reason)
    return Precision("fp32", device_type, "fp32")


def autocast(precision: Precision, enabled: bool = True) -> contextlib.AbstractContextManager:
    """``torch.autocast`` in ``precision`` on its device type; a no-op context for fp32 or when not ``enabled``."""
    if not enabled or not precision.reduced:
        return contextlib.nullcontext()
    return torch.autocast(precision.device_type, dtype=precision.dtype)


def compute_dtype(reference: torch.Tensor) -> torch.dtype:
    """The dtype a module's elementwise work should run in: autocast's where it is on, else ``reference``'s."""
    device_type = reference.device.type
    if torch.is_autocast_enabled(device_type) and reference.is_floating_point():
        return torch.get_autocast_dtype(device_type)
    return reference.dtype


def module_version(module: nn.Module) -> tuple:
    """Changes whenever a parameter or buffer of ``module`` is replaced or updated in place."""
    return tuple((t._version, t.data_ptr(), t.dtype) for t in (*module.parameters(), *module.buffers()))


#: The modules whose weights :class:`LowPrecisionWeights` casts: those autocast would cast on every call.
CAST_MODULES: tuple[type[nn.Module], ...] = (
    nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d
)


class LowPrecisionWeights:
    """The weights of a module's linear and convolution layers cast to one dtype, cached until they change.

    Running a module with these (``torch.func.functional_call``, or :meth:`installed` around any calls into
    it, e.g. an online tracker's) saves casting every weight on every call, which at tracking sizes costs
    about as much as the bf16 matrix multiplies themselves. Normalisation parameters and buffers stay
    float32 (their kernels take bf16 inputs with float32 statistics), other parameters too; run the module
    under autocast when it has layers of its own that need casting. ``frozen_only`` leaves parameters that
    require gradients alone (they train in float32 under autocast); ``channels_last`` stores 4-d convolution
    weights channels-last, which makes oneDNN's bf16 convolutions run channels-last (2-3x faster on CPU).
    """

    def __init__(
        self, module: nn.Module, dtype: torch.dtype, frozen_only: bool = False, channels_last: bool = False
    ) -> None:
        self.module = module
        self.dtype = dtype
        self.frozen_only = frozen_only
        self.channels_last = channels_last
        self._version: tuple | None = None
        self._tensors: dict[str, torch.Tensor] = {}
        self._installed = 0
        self._saved: list[tuple[nn.Module, str, nn.Parameter]] = []
        self._lock = threading.Lock()

    def tensors(self) -> Mapping[str, torch.Tensor]:
        """Parameter name -> that weight in ``dtype`` (detached; recast after any change to the module)."""
        version = module_version(self.module)
        if version != self._version:
            self._tensors = {
                f"{prefix}.{name}" if prefix else name: self._cast(p)
                for prefix, sub in self.module.named_modules()
                if isinstance(sub, CAST_MODULES)
                for name, p in sub.named_parameters(recurse=False)
                if p.is_floating_point() and not (self.frozen_only and p.requires_grad)
            }
            self._version = version
        return self._tensors

    def _cast(self, parameter: torch.Tensor) -> torch.Tensor:
        layout = torch.channels_last if self.channels_last and parameter.dim() == 4 else torch.contiguous_format
        return parameter.detach().to(self.dtype, memory_format=layout)

    def __call__(self, *args: object, **kwargs: object) -> object:
        """The module's forward with the cast weights (hooks on the module still run)."""
        return torch.func.functional_call(self.module, dict(self.tensors()), args, kwargs, strict=False)

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        """Inside the block the module's linear and convolution layers hold the cast weights (then their own
        again, once the last thread inside leaves). Code that calls the module outside such a block while
        one is open, from another thread, sees the cast weights too: keep such a module to one user."""
        with self._lock:
            if not self._installed:
                self._saved = []
                for name, tensor in self.tensors().items():
                    path, _, attribute = name.rpartition(".")
                    owner = self.module.get_submodule(path)
                    self._saved.append((owner, attribute, owner._parameters[attribute]))
                    owner._parameters[attribute] = tensor
            self._installed += 1
        try:
            yield
        finally:
            with self._lock:
                self._installed -= 1
                if not self._installed:
                    for owner, attribute, parameter in self._saved:
                        owner._parameters[attribute] = parameter
                    self._saved = []


def record(precision: Precision, autocast_tracker: bool = False) -> dict[str, str]:
    """The precision fields of a results record: what the adapter and side branches computed in (``precision``),
    what was asked (``precision_requested``) and what the frozen tracker computed in (``tracker_precision``)."""
    tracker = precision.dtype_name if autocast_tracker and precision.reduced else "float32"
    return {"precision": precision.dtype_name, "precision_requested": precision.requested, "tracker_precision": tracker}


class AutocastTracker:
    """An online tracker whose ``initialize`` and ``track`` run under autocast: the whole tracker in low precision.

    The linear and convolution weights of the tracker's network (its ``net``) are cast once (convolutions
    channels-last) and put in place during each call (:meth:`LowPrecisionWeights.installed`), so autocast
    does not cast them on every call; ``context`` (a callable returning a context manager, e.g. a fused
    model's ``autocast``) replaces all of that. Boxes and scores come back as float32 (or plain numbers)
    whatever the network computed them in. Other attributes are the wrapped tracker's.
    """

    def __init__(
        self,
        tracker: object,
        precision: Precision,
        context: Callable[[], contextlib.AbstractContextManager] | None = None,
    ) -> None:
        self.tracker = tracker
        self.precision = precision
        network = getattr(tracker, "net", None)
        if context is None and isinstance(network, nn.Module) and precision.reduced:
            weights = LowPrecisionWeights(network, precision.dtype, channels_last=True)
            context = lambda: _both(precision.autocast(), weights.installed())  # noqa: E731
        self._context = context if context is not None else precision.autocast

    def initialize(self, image: object, box: object) -> object:
        """The wrapped tracker's ``initialize`` under autocast."""
        with self._context():
            return _to_float32(self.tracker.initialize(image, box))

    def track(self, image: object) -> object:
        """The wrapped tracker's ``track`` under autocast; tensors in the result come back as float32."""
        with self._context():
            return _to_float32(self.tracker.track(image))

    def __getattr__(self, name: str) -> object:
        if name == "tracker":  # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.tracker, name)


@contextlib.contextmanager
def _both(first: contextlib.AbstractContextManager, second: contextlib.AbstractContextManager) -> Iterator[None]:
    with first, second:
        yield


def _to_float32(value: object) -> object:
    if isinstance(value, torch.Tensor) and value.is_floating_point():
        return value.float()
    if isinstance(value, tuple):
        return tuple(_to_float32(v) for v in value)
    if isinstance(value, list):
        return [_to_float32(v) for v in value]
    return value


def add_arguments(
    parser: argparse.ArgumentParser,
    what: str = "the adapter and side branches",
    default_help: str = "what the adapter was trained in, fp32 without one",
    *,
    default: str | None = None,
    auto_help: str = "bf16 where this machine runs it fast, else fp32",
    autocast_tracker: bool = True,
) -> None:
    """``--precision`` (and, for commands that run a tracker, ``--autocast-tracker``): declared once for every
    command that runs, trains or exports a fused tracker."""
    parser.add_argument(
        "--precision", default=default, choices=PRECISIONS,
        help=f"what {what} compute in (default: {default_help}; auto: {auto_help})",
    )  # fmt: skip
    if autocast_tracker:
        parser.add_argument(
            "--autocast-tracker", action="store_true",
            help="run the whole tracker (backbone and head too) under autocast in --precision, not only the adapter",
        )  # fmt: skip


__all__ = [
    "AutocastTracker",
    "DTYPES",
    "FP32",
    "PRECISIONS",
    "LowPrecisionWeights",
    "Precision",
    "PrecisionError",
    "PrecisionWarning",
    "add_arguments",
    "autocast",
    "check_precision",
    "compute_dtype",
    "cpu_fast",
    "device_fast",
    "record",
    "resolve",
]
