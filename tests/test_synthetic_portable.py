"""The renderer gives the same bits on every CPU: its primitives (data/synthetic/portable.py) use only exactly rounded
operations, and a render under emulated lower instruction sets matches the native one."""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import kornia
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

from fusion_adapter.data.synthetic import get_preset, portable, render_key, render_sequence
from fusion_adapter.data.synthetic.benchmark import SequenceKey

ROOT = Path(__file__).resolve().parents[1]
#: Sequences that exercise every code path: glass and opaque targets, refraction, camouflage, depth, infrared,
#: low light, blur bursts.
KEYS = [("rgbd-camo-tiny", SequenceKey("WubbleBubble", 1)),
        ("rgbd-camo-tiny", SequenceKey("OpaqueBox", 1, "camouflaged")),
        ("rgbt-tiny", SequenceKey("GlassBall", 1, "low-light"))]


def render_digest() -> str:
    """sha256 of the frames, masks, depth, infrared and labels of KEYS (seed 0), and two ISA-sensitive library ops
    (linspace, sigmoid), the control that shows whether an emulation took effect."""
    frames = hashlib.sha256()
    for preset, key in KEYS:
        seq = render_key(get_preset(preset), 0, key)
        for a in (seq.frames, seq.masks, seq.target_masks, seq.depth, seq.infrared, seq.boxes):
            if a is not None:
                frames.update(np.ascontiguousarray(a).tobytes())
        frames.update(json.dumps(seq.attributes, sort_keys=True).encode())
    control = torch.cat([torch.linspace(-1, 1, 192), torch.sigmoid(torch.linspace(-6, 6, 1000))])
    return json.dumps({"frames": frames.hexdigest(), "control": hashlib.sha256(control.numpy().tobytes()).hexdigest(),
                       "capability": torch.backends.cpu.get_cpu_capability()})


def _lower_isa_environment() -> dict[str, str]:
    """Switches that make every library the renderer touches take its portable code path on this CPU."""
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:  # numpy 1.x
        from numpy.core import _multiarray_umath as umath
    return {**os.environ, "OMP_NUM_THREADS": "1",
            "ATEN_CPU_CAPABILITY": "default",  # torch's kernels without AVX2 / AVX-512 (no SLEEF, no FMA)
            "ONEDNN_MAX_CPU_ISA": "SSE41", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2",
            "NPY_DISABLE_CPU_FEATURES": " ".join(umath.__cpu_dispatch__),  # numpy's baseline loops only
            "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX,-AVX2,-FMA,-AVX512F",  # libm's non-FMA variants
            "JSIMD_FORCENONE": "1"}  # libjpeg-turbo's C code


def test_a_render_under_emulated_lower_instruction_sets_has_the_same_bits() -> None:
    native = json.loads(render_digest())
    code = "from tests.test_synthetic_portable import render_digest; print(render_digest())"
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_lower_isa_environment(), capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    emulated = json.loads(run.stdout.strip().splitlines()[-1])
    assert emulated["capability"] == "DEFAULT"
    if native["capability"] != "DEFAULT":  # the switches change what torch's own kernels compute ...
        assert emulated["control"] != native["control"]
    assert emulated["frames"] == native["frames"]  # ... and not what the renderer draws


#: aten ops whose float results IEEE 754 fixes exactly (one rounding, or none) whatever kernel computes them.
EXACT_OPS = {
    "abs", "add", "add_", "amax", "amin", "any", "all", "arange", "cat", "clamp", "clamp_min", "clamp_max", "clone",
    "contiguous", "copy_", "detach", "detach_", "div", "eq", "expand", "expand_as", "flatten", "floor", "full",
    "full_like", "gather", "ge", "gt", "index", "index_put_", "index_select", "le", "lift_fresh", "lt", "max",
    "maximum", "meshgrid", "min", "minimum", "movedim", "mul", "narrow", "ne", "neg", "ones_like", "pad", "permute",
    "pow", "reciprocal", "repeat", "repeat_interleave", "reshape", "resolve_conj", "resolve_neg", "rsub",
    "searchsorted", "select", "slice", "sqrt", "stack", "sub", "sum", "to", "unbind", "unsqueeze", "view", "where",
    "zeros", "zeros_like", "__and__", "__or__", "__lshift__", "bitwise_not", "logical_not", "is_nonzero", "_to_copy",
    "item", "_local_scalar_dense",
}


class _RecordFloatOps(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.problems: set[str] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        tensors = [a for a in torch.utils._pytree.tree_leaves((args, kwargs)) if isinstance(a, torch.Tensor)]
        floating = any(t.is_floating_point() for t in tensors) or (kwargs or {}).get("dtype") in (torch.float32,
                                                                                                  torch.float64)
        if floating:
            if name not in EXACT_OPS:
                self.problems.add(str(func))
            elif name == "pow" and float(args[1]) not in (2.0, 3.0):  # x*x and x*x*x in every kernel
                self.problems.add(f"{func} with exponent {args[1]}")
            elif name == "sum":  # a float sum's order depends on the vector width
                self.problems.add(f"{func} of a float tensor")
            elif name == "arange" and not all(isinstance(a, int) for a in args):
                self.problems.add(f"{func} with non-integer arguments {args}")
        return func(*args, **(kwargs or {}))


def test_the_renderer_uses_only_exactly_rounded_torch_ops() -> None:
    mode = _RecordFloatOps()
    with mode:
        for cls in ("WubbleBubble", "Bulb", "OpaqueMug"):
            render_sequence(cls, 96, 72, 6, np.random.default_rng(3), aim={"MB", "FM", "IV", "BC", "POC"},
                            depth_rng=np.random.default_rng(1), camouflage_rng=np.random.default_rng(2),
                            thermal_rng=np.random.default_rng(5), low_light_rng=np.random.default_rng(6))
    assert not mode.problems, (f"the renderer called {sorted(mode.problems)}, whose bits differ between CPUs; "
                               "use fusion_adapter.data.synthetic.portable")


PLATFORM_MATH = [(np, name) for name in ("sin", "cos", "tan", "exp", "expm1", "log", "log1p", "log2", "power",
                                         "hypot", "arctan", "arctan2", "tanh", "sinh", "cosh")] + [
    (math, name) for name in ("sin", "cos", "tan", "exp", "log", "log2", "log10", "atan", "atan2", "pow", "hypot")]


def test_the_planning_never_calls_the_platforms_transcendental_functions(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(module: object, name: str):
        def call(*args, **kwargs):
            raise AssertionError(f"the renderer called {module.__name__}.{name}, whose bits differ between CPUs")
        return call

    for module, name in PLATFORM_MATH:
        monkeypatch.setattr(module, name, refuse(module, name))
    for cls in ("WubbleBubble", "OpaqueToy"):
        render_sequence(cls, 96, 72, 6, np.random.default_rng(4), aim={"MB", "FM", "SV", "ARC", "LR", "ROT", "OV"},
                        depth_rng=np.random.default_rng(1), camouflage_rng=np.random.default_rng(2),
                        thermal_rng=np.random.default_rng(5), low_light_rng=np.random.default_rng(6))


def test_portable_math_is_accurate_for_tensors_arrays_and_floats() -> None:
    rng = np.random.default_rng(0)
    angles, logs = rng.uniform(-400, 400, 20000), np.exp(rng.uniform(-30, 30, 20000))
    powers, (ys, xs) = rng.uniform(-80, 80, 20000), rng.normal(size=(2, 20000))
    xs[:5] = ys[:3] = 0.0
    for mine, reference, values, tol in ((portable.sin, np.sin, angles, 2e-9), (portable.cos, np.cos, angles, 2e-9),
                                         (portable.log, np.log, logs, 1e-12)):
        assert np.abs(mine(values) - reference(values)).max() < tol
        as_tensor = mine(torch.from_numpy(values).float())
        assert as_tensor.dtype == torch.float32 and (as_tensor.double().numpy() - reference(values)).max() < 2e-5
    assert np.abs(portable.exp(powers) / np.exp(powers) - 1).max() < 1e-8
    assert (portable.exp(torch.from_numpy(powers).float()).double() / torch.exp(torch.from_numpy(powers).float()
                                                                                .double()) - 1).abs().max() < 1e-6
    assert np.abs(portable.atan2(ys, xs) - np.arctan2(ys, xs)).max() < 1e-10
    assert isinstance(portable.cos(0.5), float) and portable.atan2(1.0, -1.0) == pytest.approx(3 * math.pi / 4)
    assert portable.hypot(3.0, 4.0) == 5.0 and portable.mod(-0.25, 1) == 0.75
    t = torch.rand(4, 5, 3, 7)
    assert torch.allclose(portable.tree_sum(t, 1, keepdim=True), t.sum(1, keepdim=True), atol=1e-6)
    assert torch.allclose(portable.spatial_mean(t), t.mean((2, 3), keepdim=True), atol=1e-6)
    assert torch.allclose(portable.ipow(t, 24), t ** 24, rtol=1e-5) and torch.equal(portable.ipow(t, 3), t * t * t)


def test_portable_image_ops_match_the_library_ops_they_replace() -> None:
    torch.manual_seed(0)
    image = torch.rand(2, 3, 20, 30)
    assert torch.allclose(portable.gaussian_blur(image, 5, 0.9), kornia.filters.gaussian_blur2d(image, (5, 5),
                                                                                              (0.9, 0.9)), atol=1e-6)
    assert torch.allclose(portable.box_blur3(image), kornia.filters.box_blur(image, (3, 3)), atol=1e-6)
    grey = image[:, :1]
    assert torch.allclose(portable.spatial_gradient(grey), kornia.filters.spatial_gradient(grey)[:, 0], atol=1e-6)
    for mode in ("bilinear", "bicubic"):
        expected = F.interpolate(image, size=(47, 13), mode=mode, align_corners=False)
        assert torch.allclose(portable.resize(image, (47, 13), mode), expected, atol=1e-5)
    x, y = torch.rand(2, 11, 13) * 50 - 10, torch.rand(2, 11, 13) * 40 - 10
    for padding, grid_padding, corners in (("border", "border", True), ("reflect", "reflection", True),
                                           ("reflect-edge", "reflection", False)):
        grid = (torch.stack([2 * x / 29 - 1, 2 * y / 19 - 1], -1) if corners else
                torch.stack([(2 * x + 1) / 30 - 1, (2 * y + 1) / 20 - 1], -1))
        expected = F.grid_sample(image, grid, padding_mode=grid_padding, align_corners=corners)
        assert torch.allclose(portable.sample_bilinear(image, x, y, padding), expected, atol=1e-5)
    columns, rows = torch.rand(2, 13) * 40 - 5, torch.rand(2, 11) * 30 - 5
    grid_x, grid_y = columns[:, None, :].expand(2, 11, 13), rows[:, :, None].expand(2, 11, 13)
    full = portable.sample_bilinear(image[:1], grid_x, grid_y)
    assert torch.allclose(portable.sample_axes(image[0], columns, rows), full, atol=1e-6)
    kernel = portable.motion_kernel(7, 1.0, 1.0)
    assert kernel.sum() == pytest.approx(1.0) and np.allclose(kernel, kernel.T) and kernel[0, 6] == 0
    streak = portable.motion_blur(torch.zeros(1, 1, 9, 9).index_put_((torch.tensor([0]), torch.tensor([0]),
                                                                     torch.tensor([4]), torch.tensor([4])),
                                                                    torch.tensor(1.0)), 7, 1.0, 0.0)
    assert torch.allclose(streak[0, 0, 4, 1:8], torch.full((7,), 1 / 7)) and streak[0, 0, 3].abs().max() == 0
