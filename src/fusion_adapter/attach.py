"""attach(): put a fusion adapter into a frozen tracker network through forward hooks.

Two hooks, named by a HookSpec:

* at ``image_module`` (the backbone) a forward hook reads the images (its first positional argument),
  runs the side branches on them, and files each sample's side features under a fingerprint of every
  per-sample tensor the backbone returned (and of the image itself);
* at ``feature_module`` a forward hook fingerprints each sample of its first input, fetches that
  sample's side features, and replaces the module's output (or one entry of it) by the adapter's
  fused features.

Side branches that read a second sensor (``side_input`` "aux" or "both", see :mod:`.side.base`) get its
channels through the images: a tracker hands the image module stacked crops (B,3+C,H,W), RGB then the aux
channels as uint8 / 255, and a pre-hook there splits them, so the backbone sees exactly the RGB crops it
would have seen (also while fusion is disabled) and the image hook gives the branches the aux channels.

Pairing by content, not by call order, is what keeps fusion right when a tracker stores backbone
features and re-runs the head's feature extractor on copies of them later, in other batch sizes
(pytracking's ToMP tracker does this with its memory frames every frame). The fingerprint is exact
and batch-invariant: XOR reductions of every element's bits and of the elements weighted by position,
plus the values at fixed positions.
Both caches are LRU-bounded. In eval mode without autograd, a sample whose fused result is cached is
not recomputed, so a tracker pays the adapter once per new frame.

``precision`` (``"fp32"`` by default, ``"bf16"``, ``"fp16"`` or ``"auto"``) is what the adapter and the side
branches compute in: the side branches under autocast, the adapter with cached low-precision weights and
bf16 kernels in inference (autocast over float32 weights while it trains); the fused features go back to
the tracker in its own dtype, and the frozen tracker itself stays as it is unless ``autocast_tracker``
runs all of it (backbone and head too) under autocast. Cache entries carry the precision they were
computed in, so entries of two precisions never mix.

``modules_to_save`` (PEFT's name) are tracker modules trained end to end with the adapter: each gets a
trainable copy whose parameters stand in for the originals' while fusion is enabled in the calling thread
(whichever module of the copied subtree is called first puts them in place for that call), so the
originals never change and ``disabled()`` and ``detach()`` still give the untouched tracker.

Once a FusedModel is detached, calling it, reaching the network through it (``fused.head``) or
building an online tracker on it raises instead of quietly running the plain network; the library's
online trackers check :func:`check_attached` before every frame, so a tracker built on a fused model
never goes on unfused. The network ``detach()`` returns is the untouched module.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import os
import sys
import threading
import weakref
from collections import OrderedDict
from collections.abc import Callable, ItemsView, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import nn

from . import precision as precisions
from .adapter import FeatureFusionAdapter
from .branch import aux_channels_of, aux_modality_of, declared_side_dims, run_sides
from .errors import ContractError, FusionAdapterError, OptionError, StateError
from .precision import LowPrecisionWeights, Precision
from .registry import TrackerBinding, resolve_binding
from .spec import (
    HookSpec,
    check_input,
    describe_input,
    replace_input,
    replace_output,
    resolve_submodule,
    select_input,
    select_output,
)

_SAMPLED_POSITIONS = 64
_ATTACHED: weakref.WeakKeyDictionary[nn.Module, FusedModel] = weakref.WeakKeyDictionary()
_ATTACH_LOCK = threading.Lock()
_CALL_IMPL_CODE = nn.Module._call_impl.__code__
DETACHED_MESSAGE = (
    "this FusedModel was detached, so it (and every tracker built on it) would run the plain network; attach "
    "again with fa.attach(...) to fuse, or use the network that detach() returned for the plain tracker"
)


def fingerprints(batch: torch.Tensor) -> list[bytes]:
    """One exact, batch-invariant digest per sample of ``batch`` (copies of a sample get the same one).

    Three parts, each computed per sample by elementwise operations and an XOR reduction, so that
    neither batch size nor memory layout changes them: the XOR of every element's bits, the XOR of
    every element times a fixed weight of its position (so that moved values, e.g. an object shifted on
    a plain background, change the digest), and the values at fixed positions.
    """
    flat = batch.detach().reshape(batch.shape[0], -1)
    numel = flat.shape[1]
    positions = _sample_positions(numel, flat.device)
    hashes = None
    if numel:
        values = flat if flat.is_floating_point() else flat.to(torch.float64)
        weighted = values * _position_weights(numel, values.device, values.dtype)
        hashes = torch.stack([torch.hash_tensor(flat, dim=1), torch.hash_tensor(weighted, dim=1)], 1).cpu().numpy()
    sampled = flat[:, positions].float().cpu().numpy()
    header = f"{tuple(batch.shape[1:])}{batch.dtype}".encode()
    digests = []
    for i in range(flat.shape[0]):
        h = hashlib.blake2b(header, digest_size=16)
        if hashes is not None:
            h.update(hashes[i].tobytes())
        h.update(sampled[i].tobytes())
        digests.append(h.digest())
    return digests


_POSITIONS_CACHE: dict[tuple[int, str], torch.Tensor] = {}
_WEIGHTS_CACHE: dict[tuple[int, str, torch.dtype], torch.Tensor] = {}


def _sample_positions(numel: int, device: torch.device) -> torch.Tensor:
    key = (numel, str(device))
    positions = _POSITIONS_CACHE.get(key)
    if positions is None:
        generator = torch.Generator().manual_seed(numel)
        count = min(numel, _SAMPLED_POSITIONS)
        positions = torch.randperm(numel, generator=generator)[:count].to(device)
        _POSITIONS_CACHE[key] = positions
    return positions


def _position_weights(numel: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """Fixed weights in [1, 2), one per position, in a shuffled order (a function of ``numel`` only); distinct,
    so that one value at two positions gives two products (for float32 up to 2**23 positions)."""
    key = (numel, str(device), dtype)
    weights = _WEIGHTS_CACHE.get(key)
    if weights is None:
        generator = torch.Generator().manual_seed(numel + 1)
        steps = torch.randperm(numel, generator=generator).to(torch.float64)
        weights = (1.0 + steps / numel).to(device=device, dtype=dtype)
        if len(_WEIGHTS_CACHE) > 64:  # a few sizes per tracker; keep the cache bounded all the same
            _WEIGHTS_CACHE.clear()
        _WEIGHTS_CACHE[key] = weights
    return weights


def _is_running(module: nn.Module) -> bool:
    """Whether ``module``'s forward is on this thread's call stack (for the diagnosis of a failed lookup)."""
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code is _CALL_IMPL_CODE and frame.f_locals.get("self") is module:
            return True
        frame = frame.f_back
    return False


def check_attached(net: nn.Module) -> None:
    """Raise :class:`StateError` when ``net`` is a detached FusedModel; online trackers call it before each frame,
    so that a tracker built on a fused model never goes on with the plain network."""
    if getattr(net, "attached", True) is False:
        raise StateError(DETACHED_MESSAGE)


class _SideSample(NamedTuple):
    """One sample's side features and the digest of the aux channels they were computed from (b"" for RGB)."""

    features: tuple[torch.Tensor, ...]
    source: bytes


class _LRU:
    """A thread-safe bounded mapping; ``capacity`` grows to hold at least two of the largest batches."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._items: OrderedDict[bytes, Any] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    def put(self, key: bytes, value: Any) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)

    def get(self, key: bytes) -> Any | None:
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
            return value

    def reserve(self, batch: int) -> None:
        with self._lock:
            self.capacity = max(self.capacity, 2 * batch)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


def _as_side_list(side: nn.Module | Sequence[nn.Module]) -> list[nn.Module]:
    branches = [side] if isinstance(side, nn.Module) else list(side)
    if not branches or not all(isinstance(b, nn.Module) for b in branches):
        raise OptionError("side must be an nn.Module or a non-empty list of nn.Modules (images -> feature map(s))")
    return branches


class _FusionHooks:
    """The low-level injection: hook handles, caches and switches of one fused network."""

    def __init__(
        self,
        net: nn.Module,
        adapter: FeatureFusionAdapter,
        side: list[nn.Module],
        spec: HookSpec,
        cache_size: int,
        check_finite: bool,
        precision: Precision = precisions.FP32,
    ) -> None:
        self.net = net
        self.adapter = adapter
        self.side = side
        self.spec = spec
        self.check_finite = check_finite
        self._precision = precision
        self._precision_switched = False
        self._low_weights: LowPrecisionWeights | None = None
        self._side_low: list[LowPrecisionWeights] = []
        self.side_cache = _LRU(cache_size)
        self.fused_cache = _LRU(cache_size)
        self.fused_reused = 0
        self.fused_computed = 0
        self._local = threading.local()
        image_module = self.image_module = resolve_submodule(net, spec.image_module, "HookSpec.image_module")
        self.feature_module = resolve_submodule(net, spec.feature_module, "HookSpec.feature_module")
        if self.feature_module is not image_module and any(m is self.feature_module for m in image_module.modules()):
            raise ContractError(
                f"HookSpec.feature_module {spec.feature_module!r} is inside HookSpec.image_module "
                f"{spec.image_module or '(the whole network)'!r}: it runs while the image module is still running, "
                "before the image hook has read the images and made their side features. Point image_module at the "
                f"module that takes the images and returns before {spec.feature_module!r} runs (e.g. the backbone), "
                "and feature_module at a module the network calls on that output; or fuse the image module's own "
                "output (feature_module equal to image_module, with feature_key for one entry of it)"
            )
        check_input(image_module, spec.image_input, spec.image_module)
        self._watched = [*adapter.parameters(), *self.feature_module.parameters()]
        self.aux_channels = aux_channels_of(side)
        self.handles = [
            image_module.register_forward_pre_hook(self._strip_aux, with_kwargs=True),
            image_module.register_forward_hook(self._on_images, with_kwargs=True),
            self.feature_module.register_forward_hook(self._on_features, with_kwargs=True),
        ]

    @property
    def precision(self) -> Precision:
        return self._precision

    @precision.setter
    def precision(self, value: Precision) -> None:
        """Switch precision: both caches are emptied, so no entry of the old precision is ever used again."""
        if value != self._precision:
            self.side_cache.clear()
            self.fused_cache.clear()
            self._precision_switched = True
        self._precision = value

    # --- per-thread switches -------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return not getattr(self._local, "disabled", 0)

    @contextmanager
    def disabled(self) -> Iterator[None]:
        self._local.disabled = getattr(self._local, "disabled", 0) + 1
        try:
            yield
        finally:
            self._local.disabled -= 1

    def calls(self) -> tuple[int, int]:
        """(image-module calls, feature-module calls) seen by this thread."""
        return getattr(self._local, "image_calls", 0), getattr(self._local, "feature_calls", 0)

    # --- hooks ---------------------------------------------------------------------------------
    def _strip_aux(self, module: nn.Module, args: tuple, kwargs: dict[str, Any]) -> tuple[tuple, dict] | None:
        """Before the image module: split stacked images (B,3+C,H,W) into the RGB the backbone sees and the aux
        channels the side branches read (kept for :meth:`_on_images`), also while fusion is disabled."""
        self._local.aux = None
        images = select_input(module, args, kwargs, self.spec.image_input)
        if not self.aux_channels or not isinstance(images, torch.Tensor) or images.dim() != 4:
            return None
        if images.shape[1] == 3:
            return None  # plain RGB: the branches that read aux channels refuse in _on_images
        if images.shape[1] != 3 + self.aux_channels:
            raise ContractError(
                f"images entering {self.spec.image_module!r} have {images.shape[1]} channels; the side branches read "
                f"{self.aux_channels} aux channel(s), so stacked images have 3 + {self.aux_channels}"
            )
        self._local.aux = images[:, 3:]
        return replace_input(module, args, kwargs, self.spec.image_input, images[:, :3].contiguous())

    def _on_images(self, module: nn.Module, args: tuple, kwargs: dict[str, Any], output: Any) -> None:
        aux, self._local.aux = getattr(self._local, "aux", None), None
        if not self.enabled:
            return
        self._local.image_calls = getattr(self._local, "image_calls", 0) + 1
        images = select_input(module, args, kwargs, self.spec.image_input)
        if not isinstance(images, torch.Tensor) or images.dim() != 4:
            where = describe_input(self.spec.image_input)
            raise FusionAdapterError(
                f"fusion hook at {self.spec.image_module!r} expects images (B,3,H,W) as {where}, got "
                f"{type(images).__name__ if images is not None else 'no such argument'}; point HookSpec.image_module "
                "at the module that takes the images (and HookSpec.image_input at the input the side branches see)"
            )
        batch = images.shape[0]
        self._precision_switched = False
        if images.device.type != self.precision.device_type:  # the network moved (e.g. to CUDA) after attach
            self.precision = precisions.resolve(self.precision.requested, images.device)
        side_features = self._run_side(images, aux)
        self.side_cache.reserve(batch * (2 + _count_tensors(output)))
        self.fused_cache.reserve(batch)
        # A sample's aux channels are part of its identity: one RGB crop with two depth crops fuses twice.
        sources = fingerprints(aux) if aux is not None else [b""] * batch
        samples = [_SideSample(tuple(f[i].clone() for f in side_features), sources[i]) for i in range(batch)]
        tag = self._precision_tag()
        for tensor in [images, *_iter_tensors(output)]:
            if tensor.dim() >= 1 and tensor.shape[0] == batch:
                for digest, sample in zip(fingerprints(tensor), samples):
                    self.side_cache.put(digest + tag, sample)

    def _precision_tag(self) -> bytes:
        """Part of every cache key: entries computed in one precision are never found in another."""
        return f"|{self.precision.name}".encode()

    def _run_side(self, images: torch.Tensor, aux: torch.Tensor | None) -> list[torch.Tensor]:
        """The side features of ``images`` (and their ``aux`` channels), computed (and kept) in the fused model's
        precision.

        In bf16/fp16 the branches run under autocast with their frozen linear and convolution weights cast
        once (convolutions channels-last, 2-3x faster in oneDNN's bf16 kernels than casting per call).
        """
        trainable = any(p.requires_grad for branch in self.side for p in branch.parameters())
        with torch.set_grad_enabled(trainable and torch.is_grad_enabled()), self.precision.autocast():
            if not self.precision.reduced:
                return run_sides(self.side, images, aux)
            with contextlib.ExitStack() as stack:
                for weights in self._side_weights():
                    stack.enter_context(weights.installed())
                return run_sides(self.side, images, aux)

    def _side_weights(self) -> list[LowPrecisionWeights]:
        """One cache of cast weights per side branch, in the current precision."""
        dtype = self.precision.dtype
        if [w.dtype for w in self._side_low] != [dtype] * len(self.side):
            self._side_low = [LowPrecisionWeights(b, dtype, frozen_only=True, channels_last=True) for b in self.side]
        return self._side_low

    def _run_adapter(self, main: torch.Tensor, sides: list[torch.Tensor]) -> torch.Tensor:
        """The adapter in the fused model's precision; its output in the dtype of ``main`` (the tracker's).

        In inference (no autograd) a reduced precision runs with the adapter's weights cast once and cached
        (recast when they change), which saves casting them on every call; with autograd it runs under
        autocast, so float32 weights (the optimizer's master copy) receive the gradients.
        """
        precision = self.precision
        if not precision.reduced:
            return self.adapter(main, sides)
        if torch.is_grad_enabled() and any(p.requires_grad for p in self.adapter.parameters()):
            with precision.autocast():
                return self.adapter(main, sides)
        if self._low_weights is None or self._low_weights.dtype != precision.dtype:
            self._low_weights = LowPrecisionWeights(self.adapter, precision.dtype)
        return self._low_weights(main, sides)

    def _on_features(self, module: nn.Module, args: tuple, kwargs: dict[str, Any], output: Any) -> Any:
        if not self.enabled:
            return None
        self._local.feature_calls = getattr(self._local, "feature_calls", 0) + 1
        main = select_output(output, self.spec)
        # The sample key: the images themselves when the image module is fused, else the features it returned.
        same = module is self.image_module
        which = self.spec.image_input if same else None
        source = select_input(module, args, kwargs, which)
        if not isinstance(source, torch.Tensor) or source.dim() < 1 or source.shape[0] != main.shape[0]:
            what = describe_input(which)
            raise FusionAdapterError(
                f"fusion hook at {self.spec.feature_module!r}: {what} must be the per-sample "
                f"{'images' if same else 'backbone features (or images)'} the fused output comes from"
            )
        digests = fingerprints(source)
        reuse = not self.adapter.training and not torch.is_grad_enabled()
        context = _call_digests(args, kwargs, source, main.shape[0]) if reuse else [b""] * len(digests)
        fused = self._fuse(main, digests, context)
        return replace_output(output, self.spec, fused)

    def _fuse(self, main: torch.Tensor, digests: list[bytes], context: list[bytes] | None) -> torch.Tensor:
        """Fused features of ``main``: the side features are found by ``digests`` (the samples' keys); a cached
        result is reused when ``context`` (digests of the feature module's other inputs; None: not comparable)
        matches too."""
        reuse = context is not None and not self.adapter.training and not torch.is_grad_enabled()
        state = self._state_token() if reuse else b""
        tag = self._precision_tag()
        entries = [self.side_cache.get(digest + tag) for digest in digests]
        keys = [
            digest + extra + (e.source if e is not None else b"") + state
            for digest, extra, e in zip(digests, context or [b""] * len(digests), entries)
        ]
        cached = [self.fused_cache.get(key) for key in keys] if reuse else [None] * len(keys)
        # Without reuse every sample is computed; with it, each missing key once (a batch may repeat a frame).
        first_of: dict[bytes, int] = {}
        todo = []
        for i, (key, hit) in enumerate(zip(keys, cached)):
            if hit is None and not (reuse and key in first_of):
                first_of.setdefault(key, len(todo))
                todo.append(i)
        self.fused_reused += len(keys) - len(todo)
        if not todo:
            return torch.stack(cached)
        sides = []
        for i in todo:
            if entries[i] is None:
                raise ContractError(self._unpaired_message())
            sides.append(entries[i].features)
        side_batches = [torch.stack([s[k] for s in sides]) for k in range(len(sides[0]))]
        index = torch.tensor(todo, device=main.device)
        computed = self._run_adapter(main.index_select(0, index), side_batches)
        self.fused_computed += len(todo)
        if self.check_finite and not torch.isfinite(computed).all():
            where = "main features" if not torch.isfinite(main).all() else (
                "side features"
                if not all(torch.isfinite(s).all() for s in side_batches)
                else "adapter weights or output"
            )
            raise FloatingPointError(
                f"the fused output at {self.spec.feature_module!r} holds NaN/Inf (first non-finite input: {where}); "
                "check the inputs and the adapter weights, or lower the learning rate if this happened in training"
            )
        if len(todo) == len(keys):
            result = computed
        else:
            result = torch.stack(
                [hit if hit is not None else computed[first_of[key]] for key, hit in zip(keys, cached)]
            )
        if reuse:
            for j, i in enumerate(todo):
                self.fused_cache.put(keys[i], computed[j].clone())
        return result

    def _unpaired_message(self) -> str:
        """Why the feature module's input has no side features, as far as this thread's calls tell."""
        feature, image = self.spec.feature_module, self.spec.image_module
        if self._precision_switched:
            return (
                f"the precision changed (to {self.precision.name}) after these features' images passed {image!r}, "
                "and side features of another precision are never reused; run the network on the images again "
                "(initialize an online tracker again after changing the precision)"
            )
        if _is_running(self.image_module):
            return (
                f"{feature!r} ran while {image!r} was still running (the image module calls it), so the images' side "
                f"features did not exist yet: the image hook reads them when {image!r} returns. Point "
                f"HookSpec.image_module at a module that returns before {feature!r} runs (e.g. the backbone)"
            )
        if self.calls()[0] == 0:
            return (
                f"{feature!r} received features whose image never passed {image!r} while the adapter was attached "
                f"(it never ran in this thread), so no side features were made; run the network (or its {image!r}) "
                "on the images first, or point HookSpec.image_module at the module that takes the images"
            )
        return (
            f"{feature!r} received features that are not (a copy of) a tensor {image!r} returned while the adapter "
            "was attached (the network changes that output before passing it on, or the images went through with "
            f"fusion disabled), or whose side features were evicted from the cache of {self.side_cache.capacity} "
            f"samples. Point HookSpec.image_module at the module whose output {feature!r} takes, or raise cache_size "
            "in fa.attach() if a tracker keeps more memory frames than that."
        )

    def _state_token(self) -> bytes:
        """Changes whenever adapter or feature-module weights change (in-place updates bump _version)."""
        parts = [(p._version, p.data_ptr()) for p in self._watched]
        return repr((parts, self.adapter.side_only, self.precision.name)).encode()

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()
        self.handles.clear()
        self.side_cache.clear()
        self.fused_cache.clear()


def _call_digests(args: tuple, kwargs: dict[str, Any], source: torch.Tensor, batch: int) -> list[bytes] | None:
    """Per-sample digests of a call's inputs besides ``source`` (a one-stream backbone's template, its options), so
    that a fused result is reused only for the same inputs; None when an input cannot be compared by value."""
    parts: list[list[bytes]] = []
    inputs: list[tuple[Any, Any]] = [*enumerate(args), *sorted(kwargs.items())]
    index = 0
    while index < len(inputs):
        name, value = inputs[index]
        index += 1
        if isinstance(value, (list, tuple)) and any(isinstance(v, torch.Tensor) for v in value):
            inputs.extend((f"{name}[{i}]", v) for i, v in enumerate(value))  # a list of images (SeqTrack's)
            continue
        if value is source:
            continue
        if isinstance(value, torch.Tensor):
            per_sample = value.dim() >= 1 and value.shape[0] == batch
            parts.append(fingerprints(value) if per_sample else fingerprints(value.unsqueeze(0)) * batch)
        elif value is None or isinstance(value, (bool, int, float, str)) or (
            isinstance(value, (list, tuple)) and all(isinstance(v, (bool, int, float, str)) for v in value)
        ):
            parts.append([f"{name}={value!r}".encode()] * batch)
        else:
            return None
    return [b"".join(sample) for sample in zip(*parts)] if parts else [b""] * batch


def _iter_tensors(value: Any) -> Iterator[torch.Tensor]:
    if isinstance(value, torch.Tensor):
        yield value
    elif isinstance(value, dict):
        for item in value.values():
            yield from _iter_tensors(item)
    elif isinstance(value, (list, tuple)):
        for item in value:
            yield from _iter_tensors(item)


def _count_tensors(value: Any) -> int:
    return sum(1 for _ in _iter_tensors(value))


class _ModulesToSave:
    """Trainable copies of tracker modules (``modules_to_save``), in place of the originals' parameters while
    ``enabled()`` holds in the calling thread.

    Every module of a copied subtree carries a pre-hook and an always-called hook: the first call into the
    subtree on a thread puts the copy's parameters in place for the whole subtree (so direct calls to a
    submodule and parameters read as attributes inside it both see them) and the end of that call puts the
    originals back. A lock per subtree keeps other threads out while the copy's parameters are in place.
    """

    def __init__(self, net: nn.Module, paths: Sequence[str], enabled: Callable[[], bool]) -> None:
        self.paths = tuple(paths)
        self.enabled = enabled
        self.copies = nn.ModuleDict()
        self._local = threading.local()
        self._swaps: dict[str, list[tuple[nn.Module, str, nn.Parameter]]] = {}
        self._locks = {path: threading.RLock() for path in self.paths}
        self.handles: list[torch.utils.hooks.RemovableHandle] = []
        for path in self.paths:
            original = resolve_submodule(net, path, "modules_to_save entry")
            twin = _plain_copy(original).requires_grad_(True)
            self.copies[_copy_key(path)] = twin
            self._swaps[path] = [
                (owner, name, twin_owner._parameters[name])
                for (_, owner), (_, twin_owner) in zip(original.named_modules(), twin.named_modules())
                for name, parameter in owner._parameters.items()
                if parameter is not None
            ]
            for module in original.modules():
                self.handles.append(module.register_forward_pre_hook(self._enter(path)))
                self.handles.append(module.register_forward_hook(self._leave(path), always_call=True))

    def named_parameters(self) -> dict[str, nn.Parameter]:
        """The copies' parameters by their names in the network (``head.classifier.weight``), shared ones once."""
        return {f"{path}.{name}": p for path in self.paths for name, p in self.copies[_copy_key(path)].named_parameters()}

    def _enter(self, path: str) -> Callable[..., None]:
        def hook(module: nn.Module, args: tuple) -> None:
            stack = self._stack()
            active = self.enabled()
            if active and not any(entry[0] == path and entry[1] is not None for entry in stack):
                self._locks[path].acquire()
                saved = [(owner, name, owner._parameters[name]) for owner, name, _ in self._swaps[path]]
                for owner, name, tuned in self._swaps[path]:
                    owner._parameters[name] = tuned
                stack.append((path, saved, module))
            else:
                stack.append((path, None, module))

        return hook

    def _leave(self, path: str) -> Callable[..., None]:
        def hook(module: nn.Module, args: tuple, output: Any) -> None:
            stack = self._stack()
            if not stack or stack[-1][0] != path or stack[-1][2] is not module:
                return
            _, saved, _ = stack.pop()
            if saved is not None:
                for owner, name, previous in saved:
                    owner._parameters[name] = previous
                self._locks[path].release()

        return hook

    def _stack(self) -> list[tuple[str, list | None, nn.Module]]:
        if not hasattr(self._local, "stack"):
            self._local.stack = []
        return self._local.stack

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()
        self.handles.clear()


_CALL_HOOKS = ("_forward_hooks", "_forward_hooks_with_kwargs", "_forward_hooks_always_called", "_forward_pre_hooks",
               "_forward_pre_hooks_with_kwargs", "_backward_hooks", "_backward_pre_hooks")  # fmt: skip


def _plain_copy(module: nn.Module) -> nn.Module:
    """A deep copy of ``module`` without the call hooks on it (which may hold a whole fused model)."""
    memo: dict[int, Any] = {}
    for sub in module.modules():
        for name in _CALL_HOOKS:
            hooks = sub.__dict__.get(name)
            if isinstance(hooks, dict):
                memo[id(hooks)] = type(hooks)()
    return copy.deepcopy(module, memo)


def _copy_key(path: str) -> str:
    """A module path as an nn.ModuleDict key (which may not hold dots)."""
    return path.replace(".", "__")


def _check_modules_to_save(net: nn.Module, paths: Sequence[str]) -> tuple[str, ...]:
    """The paths, each a submodule of ``net`` and none inside another."""
    if isinstance(paths, str):
        raise FusionAdapterError(f"modules_to_save is a list of module paths, got the string {paths!r}; wrap it: [{paths!r}]")
    paths = tuple(paths)
    for path in paths:
        if not isinstance(path, str) or not path:
            raise FusionAdapterError(f"modules_to_save entries are dotted module paths of the network, got {path!r}")
        resolve_submodule(net, path, "modules_to_save entry")
    for a in paths:
        for b in paths:
            if a != b and b.startswith(a + "."):
                raise FusionAdapterError(f"modules_to_save lists {b!r} inside {a!r}; list only {a!r}")
    if len(set(paths)) != len(paths):
        raise FusionAdapterError(f"modules_to_save lists a module twice: {list(paths)}")
    return paths


class FusedModel(nn.Module):
    """A frozen tracker network with a fusion adapter in it; behaves like the network it wraps.

    Attribute access falls through to the network (``fused.extract_backbone(...)``), ``fused(...)``
    calls it, ``train()`` trains only the adapter (frozen parts stay in eval mode), ``disabled()``
    gives back the original tracker inside a ``with`` block (in the calling thread), and ``detach()``
    removes every hook, restores the network's flags and returns the network; after it, calling ``fused``,
    attribute access that falls through to the network and ``online_tracker()`` raise :class:`StateError`.
    ``precision`` (settable) is what the adapter and side branches compute in; with ``autocast_tracker``
    calling ``fused`` and its online trackers run the whole network under autocast in that precision.
    ``modules_to_save`` are the tracker modules that train with the adapter, as trainable copies (see the
    module docstring); :meth:`save` writes everything :func:`fa.load_fused <fusion_adapter.load_fused>` reads.
    """

    def __init__(
        self,
        net: nn.Module,
        adapter: FeatureFusionAdapter,
        side: list[nn.Module],
        spec: HookSpec,
        binding: TrackerBinding | None,
        tracker_name: str | None,
        cache_size: int,
        check_finite: bool,
        precision: Precision = precisions.FP32,
        autocast_tracker: bool = False,
        modules_to_save: Sequence[str] = (),
    ) -> None:
        super().__init__()
        self.net = net
        self.adapter = adapter
        self.side = nn.ModuleList(side)
        self.spec = spec
        self.binding = binding
        self.tracker_name = tracker_name
        self._saved_flags = {
            "requires_grad": {id(p): p.requires_grad for m in (net, *side) for p in m.parameters()},
            "training": {id(m): m.training for root in (net, *side) for m in root.modules()},
        }
        for module in (net, *side):
            module.requires_grad_(False)
            module.eval()
        adapter.requires_grad_(True)
        self._saved = _ModulesToSave(net, modules_to_save, lambda: self.hooks.enabled)
        self.saved_modules = self._saved.copies
        self._hooks: _FusionHooks | None = _FusionHooks(
            net, adapter, side, spec, cache_size, check_finite, precision
        )
        self._hooks._watched.extend(self._saved.named_parameters().values())
        self.autocast_tracker = autocast_tracker
        self.train(adapter.training)

    def __getattr__(self, name: str) -> Any:
        try:
            return super().__getattr__(name)
        except AttributeError:
            modules = self.__dict__.get("_modules", {})
            if "net" in modules:
                if self.__dict__.get("_hooks") is None:
                    raise StateError(DETACHED_MESSAGE) from None
                return getattr(modules["net"], name)
            raise

    @property
    def attached(self) -> bool:
        return self._hooks is not None

    @property
    def hooks(self) -> _FusionHooks:
        if self._hooks is None:
            raise StateError(DETACHED_MESSAGE)
        return self._hooks

    @property
    def aux_channels(self) -> int:
        """Aux channels the side branches read: online trackers crop stacked frames H x W x (3 + this)."""
        return self.hooks.aux_channels

    @property
    def sensor(self) -> dict[str, Any] | None:
        """The second sensor the frames must come from (:mod:`fusion_adapter.sensor`): what the adapter was trained
        on when that is recorded (``load_fused``, the trainer), else what the side branches declare (modality and
        channels); None when the branches read RGB only. Online trackers carry it and the runner and the TraX
        server check frames against it; set it to None to skip the modality and preparation checks."""
        if "_sensor" in self.__dict__:
            return self.__dict__["_sensor"]
        if not self.aux_channels:
            return None
        modality = aux_modality_of(list(self.side))
        return {"channels": self.aux_channels, **({"modality": modality} if modality else {})}

    @sensor.setter
    def sensor(self, record: dict[str, Any] | None) -> None:
        self.__dict__["_sensor"] = None if record is None else dict(record)

    @property
    def precision(self) -> Precision:
        """What the adapter and side branches compute in (resolved: ``auto`` has become bf16 or fp32)."""
        return self.hooks.precision

    @precision.setter
    def precision(self, value: str | Precision) -> None:
        """Switch precision; cached side features and fused results of the other precision are never reused."""
        self.hooks.precision = precisions.resolve(value, _device_of(self.net, self.adapter))

    @property
    def autocast_tracker(self) -> bool:
        """Whether the whole network (backbone and head too) runs under autocast in :attr:`precision`."""
        return self.__dict__["_autocast_tracker"]

    @autocast_tracker.setter
    def autocast_tracker(self, value: bool) -> None:
        if not isinstance(value, bool):
            raise FusionAdapterError(f"autocast_tracker must be True or False, got {value!r}")
        self.__dict__["_autocast_tracker"] = value

    @contextmanager
    def autocast(self) -> Iterator[None]:
        """The context the whole tracker runs in: with ``autocast_tracker`` (outside ``disabled()``) autocast in
        :attr:`precision`, the network's frozen linear and convolution weights cast once and put in place;
        else nothing. ``fused(...)`` and :meth:`online_tracker` trackers enter it."""
        precision = self.precision
        if not (self.autocast_tracker and precision.reduced and self.hooks.enabled):
            yield
            return
        weights = self.__dict__.get("_net_weights")
        if weights is None or weights.dtype != precision.dtype:
            weights = self.__dict__["_net_weights"] = LowPrecisionWeights(
                self.net, precision.dtype, frozen_only=True, channels_last=True
            )
        with precision.autocast(), weights.installed():
            yield

    def precision_record(self) -> dict[str, str]:
        """What results made with this model computed in, for their records (see ``fa.eval.run_tracker``)."""
        return precisions.record(self.precision, self.autocast_tracker)

    def provenance(self) -> dict[str, Any]:
        """What identifies results made with this model now (``fa.eval.run_tracker`` records it): the tracker, the
        adapter's folder (None when it was not loaded from one) and identity, and the precision. Inside
        :meth:`disabled` the network is the frozen tracker, so there is no adapter: adapter and identity are None,
        and ``network_sha256`` names the frozen weights, as for ``fa.trackers.create_tracker``'s trackers."""
        from .checkpoint import fused_identity
        from .state_dict import network_digest

        name = self.tracker_name or type(self.net).__name__
        if not self.hooks.enabled:
            frozen = {"adapter": None, "adapter_sha256": None, "network_sha256": network_digest(self.net)}
            return {"tracker": name, **frozen, **self.precision_record()}
        info = getattr(self.adapter, "checkpoint_info", None)
        folder = None if info is None or info.path is None else str(info.path.resolve())
        return {"tracker": name, "adapter": folder, "adapter_sha256": fused_identity(self), **self.precision_record()}

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        """Call the network; raises if its image module ran but its feature module did not."""
        hooks = self.hooks
        images_before, features_before = hooks.calls()
        with self.autocast():
            output = self.net(*args, **kwargs)
        images_after, features_after = hooks.calls()
        if hooks.enabled and images_after > images_before and features_after == features_before:
            raise ContractError(
                f"the network ran {self.spec.image_module!r} but never {self.spec.feature_module!r}, so nothing "
                "was fused; check HookSpec.feature_module"
            )
        return output

    def train(self, mode: bool = True) -> FusedModel:
        """Train only the adapter; the network and side branches stay in eval mode (BatchNorm frozen)."""
        self.training = mode
        self.adapter.train(mode)
        self.net.eval()
        self.side.eval()
        return self

    @contextmanager
    def disabled(self) -> Iterator[FusedModel]:
        """Inside the block the network computes exactly what it did before attach (this thread only)."""
        with self.hooks.disabled():
            yield self

    def detach(self) -> nn.Module:
        """Remove every hook, restore requires_grad and train/eval flags, and return the network."""
        net = self.net
        if self._hooks is None:
            return net
        self._hooks.remove()
        self._hooks = None
        self._saved.remove()
        for root in (net, *self.side):
            for p in root.parameters():
                p.requires_grad_(self._saved_flags["requires_grad"].get(id(p), p.requires_grad))
            for m in root.modules():
                m.training = self._saved_flags["training"].get(id(m), m.training)
        with _ATTACH_LOCK:
            if _ATTACHED.get(net) is self:
                del _ATTACHED[net]
        return net

    def online_tracker(self, **params: Any) -> Any:
        """The binding's online tracker running on this fused network, in eval mode (fused results reused)."""
        if self._hooks is None:  # a detached model refuses, as every tracker built on it does
            raise StateError(DETACHED_MESSAGE)
        if self.binding is None or self.binding.tracker_factory is None:
            raise StateError("this network's binding has no online tracker; attach with tracker=NAME of one that has")
        tracker = self.binding.tracker_factory(self.eval(), **params)
        if self.autocast_tracker and self.precision.reduced:
            tracker = precisions.AutocastTracker(tracker, self.precision, context=self.autocast)
        tracker.provenance = _LiveProvenance(self)
        tracker.sensor = self.sensor
        return tracker

    def trainable_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        """(name, parameter) of everything that would train."""
        return ((n, p) for n, p in self.named_parameters() if p.requires_grad)

    def trainable_parameters_report(self) -> str:
        """PEFT-style one-liner: trainable / all parameters."""
        trainable = sum(p.numel() for _, p in self.trainable_parameters())
        total = sum(p.numel() for p in self.parameters())
        share = 100.0 * trainable / max(total, 1)
        return f"trainable params: {trainable:,} || all params: {total:,} || trainable%: {share:.4f}"

    def print_trainable_parameters(self) -> None:
        print(self.trainable_parameters_report())

    @property
    def modules_to_save(self) -> tuple[str, ...]:
        """The tracker modules (dotted paths) that train end to end with the adapter, as trainable copies."""
        return self._saved.paths

    def tuned_parameters(self) -> dict[str, nn.Parameter]:
        """The trainable copies' parameters, named as in the network (``head.classifier.weight``)."""
        return self._saved.named_parameters()

    def load_tuned_parameters(self, state: Mapping[str, torch.Tensor], source: str = "fine-tuned weights") -> None:
        """Copy the weights of ``modules_to_save`` (named as in the network) into their trainable copies."""
        from .state_dict import CheckpointError

        own = self.tuned_parameters()
        unknown = sorted(set(state) - set(own))
        if unknown:
            raise CheckpointError(
                f"{source} holds weights of {unknown[:5]}, which are not in this model's modules_to_save "
                f"{list(self.modules_to_save)}; attach with the modules the run trained"
            )
        mismatched = [f"{n}: {tuple(v.shape)} vs {tuple(own[n].shape)}" for n, v in state.items() if v.shape != own[n].shape]
        if mismatched:
            raise CheckpointError(f"{source} does not fit this network: {mismatched[:5]}")
        with torch.no_grad():
            for name, value in state.items():
                own[name].copy_(value)

    def save(self, directory: str | os.PathLike, **training: Any) -> Path:
        """Write what :func:`fa.load_fused <fusion_adapter.load_fused>` reads to ``directory``: the adapter, the side
        branches' specs, the binding (or hook spec), the precision, the digest of the frozen parts and the weights
        of ``modules_to_save``; ``training`` is free-form JSON-ready information about the run. Returns the folder."""
        from .checkpoint import save_fused

        return save_fused(self, directory, **training)


class _LiveProvenance(Mapping[str, Any]):
    """A fused model's provenance read when the runner reads it, so that a tracker made outside a
    ``fused.disabled()`` block and run inside it (or the other way round) is recorded as what it ran as."""

    def __init__(self, fused: FusedModel) -> None:
        self._fused = fused

    def __getitem__(self, key: str) -> Any:
        return self._fused.provenance()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._fused.provenance())

    def __len__(self) -> int:
        return len(self._fused.provenance())

    def items(self) -> ItemsView[str, Any]:  # one reading of the model (its identity hashes the weights), not one a key
        return self._fused.provenance().items()


def attach(
    net: nn.Module,
    adapter: FeatureFusionAdapter,
    side: nn.Module | Sequence[nn.Module],
    *,
    tracker: str | TrackerBinding | None = None,
    spec: HookSpec | None = None,
    cache_size: int = 64,
    check_finite: bool = True,
    precision: str = "fp32",
    autocast_tracker: bool = False,
    modules_to_save: Sequence[str] = (),
) -> FusedModel:
    """Fuse ``side``'s features into ``net`` with ``adapter``; the hook points come from ``tracker`` or ``spec``.

    The network and side branches are frozen (requires_grad False, eval mode) and the adapter moves
    to the network's device. ``cache_size`` bounds the per-sample side-feature and fused-result caches.
    ``precision`` (``"fp32"``, ``"bf16"``, ``"fp16"`` or ``"auto"``: bf16 where the device runs it fast) is
    what the adapter and side branches compute in; the tracker gets the fused features in its own dtype
    and is otherwise untouched, unless ``autocast_tracker=True`` runs all of it under autocast too.
    ``modules_to_save`` names tracker modules (dotted paths, e.g. ``["head"]``) that train end to end with the
    adapter: they get trainable copies, used while fusion is enabled (the module docstring says how).
    """
    if not isinstance(autocast_tracker, bool):
        raise FusionAdapterError(f"autocast_tracker must be True or False, got {autocast_tracker!r}")
    precisions.check_precision(precision)
    if (tracker is None) == (spec is None):
        raise FusionAdapterError("give exactly one of tracker=NAME (a registered binding) or spec=fa.HookSpec(...)")
    if not isinstance(net, nn.Module):
        raise OptionError(f"net must be an nn.Module, got {type(net).__name__}")
    if isinstance(net, FusedModel):
        raise StateError("net is already a FusedModel; attach to the network itself (fused.detach() returns it)")
    if hasattr(net, "_orig_mod"):
        raise OptionError("net is a torch.compile'd module: attach the adapter first, then compile the FusedModel")
    if not isinstance(adapter, FeatureFusionAdapter):
        raise OptionError(f"adapter must be a fa.FeatureFusionAdapter, got {type(adapter).__name__}")
    branches = _as_side_list(side)
    binding = resolve_binding(tracker) if tracker is not None else None
    tracker_name = tracker if isinstance(tracker, str) else None
    if binding is not None:
        spec = binding.hook_spec
        config = adapter.config
        if config.main_dim != binding.feature_dim:
            raise FusionAdapterError(
                f"the adapter has main_dim={config.main_dim} but {tracker_name or 'the binding'} fuses "
                f"{binding.feature_dim}-channel features; build it with main_dim={binding.feature_dim}"
            )
        wanted, scale = binding.output_norm_scale, config.l2_norm_scale
        if config.out_norm == "l2" and wanted is None:
            raise FusionAdapterError(
                f"the adapter ends in an InstanceL2Norm but {tracker_name or 'the binding'} fuses raw features "
                "(feature_norm='none') whose norm varies per image; build the adapter with out_norm='none' "
                "(FeatureFusionAdapter.for_tracker does)"
            )
        if config.out_norm == "l2" and abs(scale - wanted) > 1e-6 * wanted:
            raise FusionAdapterError(
                f"the adapter normalises its output to scale {scale:.6g} but {tracker_name or 'the binding'}'s "
                f"features have scale {wanted:.6g}, so its head would see features of the wrong norm; build the "
                f"adapter with out_norm_scale={wanted!r}"
            )
    recorded = getattr(adapter, "checkpoint_info", None)
    if recorded is not None and recorded.tracker and tracker_name and recorded.tracker != tracker_name:
        raise FusionAdapterError(
            f"this adapter was trained for tracker {recorded.tracker!r} but is being attached to {tracker_name!r}; "
            "load the adapter made for this tracker"
        )
    declared = declared_side_dims(branches)
    if declared is not None and declared != adapter.config.side_dims:
        raise FusionAdapterError(
            f"the side branches declare outputs with channels {declared} (their feature_info) but the adapter "
            f"expects side_dims={adapter.config.side_dims}; build the adapter with side_dims={declared}"
        )
    if cache_size < 1:
        raise FusionAdapterError("cache_size must be at least 1")
    modules_to_save = _check_modules_to_save(net, modules_to_save)
    with _ATTACH_LOCK:
        if net in _ATTACHED:
            raise StateError(
                "this network already has a fusion adapter attached; call fused.detach() on the existing FusedModel "
                "before attaching another"
            )
        reference = next(net.parameters(), None)
        if reference is not None:
            adapter.to(device=reference.device)
        resolved = precisions.resolve(precision, _device_of(net, adapter))
        fused = FusedModel(
            net, adapter, branches, spec, binding, tracker_name, cache_size, check_finite, resolved, autocast_tracker,
            modules_to_save,
        )  # fmt: skip
        _ATTACHED[net] = fused
    return fused


def _device_of(net: nn.Module, adapter: nn.Module) -> torch.device:
    """The device the fused model computes on: the network's, else the adapter's (CPU without parameters)."""
    for module in (net, adapter):
        reference = next(module.parameters(), None)
        if reference is not None:
            return reference.device
    return torch.device("cpu")
