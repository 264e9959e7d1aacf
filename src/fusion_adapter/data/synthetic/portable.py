"""Math and image primitives that give the same bits on every CPU, so a preset and seed render the same benchmark
everywhere.

The library versions of these functions do not: torch's ``exp``/``sin``/``sigmoid``/``pow`` switch between SLEEF
and the C library at a tail whose length depends on the vector width (16 elements under AVX2, 32 under AVX-512),
a float ``sum`` of a short row is a vectorized or a scalar loop depending on the same width (the Gaussian kernels
kornia normalises), convolutions run oneDNN kernels chosen per instruction set, ``linspace``, ``grid_sample`` and
``interpolate`` round differently with and without FMA, and numpy's float64 ``sin``/``exp`` call SVML on AVX-512
machines and the C library elsewhere. Everything here is built from operations that IEEE 754 rounds exactly once
(``+ - * /``, ``sqrt``, ``floor``, comparisons, selection, gathers and exact bit manipulation), evaluated in a fixed
order; functions take torch tensors (float32 in the renderer) or numpy arrays and Python floats (float64, for the
planning), and return the same kind. Their accuracy (about 1e-7 relative) is far below what the uint8 frames show.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypeVar

import numpy as np
import torch
import torch.nn.functional as F

Tensor = torch.Tensor
Array = TypeVar("Array", Tensor, np.ndarray, float)

LOG2E = 1.4426950408889634
LN2_HI = 0.693145751953125  # 16 significant bits: k * LN2_HI is exact for every k used
LN2_LO = 1.4286068203094173e-06
INV_PI = 1 / math.pi
PI_A, PI_B = 3.140625, 9.670257568359375e-04  # pi in three parts; q * PI_A and q * PI_B are exact for every q used
PI_C = math.pi - PI_A - PI_B
HALF_PI = math.pi / 2
SQRT_HALF = math.sqrt(0.5)
#: Series coefficients: exp (1 / n!), sin / r ((-1)**n / (2n + 1)!), atanh(s) / s (1 / (2n + 1)) and atan(t) / t.
_EXP = [1 / math.factorial(n) for n in range(8)]
_SIN = [(-1) ** n / math.factorial(2 * n + 1) for n in range(7)]
_ATANH = [1 / (2 * n + 1) for n in range(8)]
_ATAN = [(-1) ** n / (2 * n + 1) for n in range(7)]


def _is_torch(x: object) -> bool:
    return isinstance(x, torch.Tensor)


def _as_array(x: Array) -> Tensor | np.ndarray:
    return x if _is_torch(x) else np.asarray(x, dtype=np.float64)


def _back(out: Tensor | np.ndarray, like: Array) -> Array:
    """A Python number in gives a Python float out; arrays and tensors give their own kind."""
    return float(out) if isinstance(like, (int, float)) else out


def _floor(x: Tensor | np.ndarray) -> Tensor | np.ndarray:
    return torch.floor(x) if _is_torch(x) else np.floor(x)


def _where(c: Tensor | np.ndarray, a: object, b: object) -> Tensor | np.ndarray:
    return torch.where(c, a, b) if _is_torch(c) else np.where(c, a, b)


def _clip(x: Tensor | np.ndarray, lo: float, hi: float) -> Tensor | np.ndarray:
    return x.clamp(lo, hi) if _is_torch(x) else np.clip(x, lo, hi)


def _horner(x: Tensor | np.ndarray, coefficients: Sequence[float]) -> Tensor | np.ndarray:
    """c0 + x * (c1 + x * (c2 + ...)), highest term first."""
    out = x * coefficients[-1]
    for c in reversed(coefficients[1:-1]):
        out = (out + c) * x
    return out + coefficients[0]


def _pow2(k: Tensor | np.ndarray, like: Tensor | np.ndarray) -> Tensor | np.ndarray:
    """2**k for integer-valued ``k`` in the normal range, assembled from the exponent bits (exact)."""
    if not _is_torch(k):
        return np.ldexp(np.ones_like(like), k.astype(np.int64))
    if like.dtype == torch.float64:
        return ((k.to(torch.int64) + 1023) << 52).view(torch.float64)
    return ((k.to(torch.int32) + 127) << 23).view(torch.float32)


def exp(x: Array) -> Array:
    """e**x: x = k ln 2 + r with |r| <= ln(2) / 2, a degree-7 series in r, times 2**k."""
    a = _as_array(x)
    single = _is_torch(a) and a.dtype != torch.float64
    a = _clip(a, -87.0, 88.0) if single else _clip(a, -708.0, 709.0)
    k = _floor(a * LOG2E + 0.5)
    r = (a - k * LN2_HI) - k * LN2_LO
    return _back(_horner(r, _EXP) * _pow2(k, a), x)


def log(x: Array) -> Array:
    """Natural logarithm of x > 0: x = m 2**e with m in [sqrt(1/2), sqrt(2)), then the atanh series of m."""
    a = _as_array(x)
    m, e = torch.frexp(a) if _is_torch(a) else np.frexp(a)
    low = m < SQRT_HALF
    m = _where(low, m * 2, m)
    e = (e - low.to(e.dtype)) if _is_torch(a) else (e - low)
    e = e.to(a.dtype) if _is_torch(a) else e.astype(np.float64)
    s = (m - 1) / (m + 1)
    z = s * s
    series = _horner(z, _ATANH)
    return _back(e * LN2_HI + (e * LN2_LO + 2 * s * series), x)


def _sin_reduced(a: Tensor | np.ndarray, quarter: bool) -> Tensor | np.ndarray:
    """(-1)**q sin(r) for r = a - q pi (nearest q) or, with ``quarter``, r = a - q pi - pi/2 (q = floor(a / pi)):
    an odd series to r**13 on |r| <= pi/2."""
    q = _floor(a * INV_PI + (0.0 if quarter else 0.5))
    r = ((a - q * PI_A) - q * PI_B) - q * PI_C
    if quarter:
        r = r - HALF_PI
    sign = 1 - 2 * (q - 2 * _floor(q * 0.5))
    return r * _horner(r * r, _SIN) * sign


def sin(x: Array) -> Array:
    """sin x."""
    return _back(_sin_reduced(_as_array(x), False), x)


def cos(x: Array) -> Array:
    """cos x = -(-1)**q sin(x - q pi - pi/2) with q = floor(x / pi)."""
    return _back(-_sin_reduced(_as_array(x), True), x)


def atan2(y: Array, x: Array) -> Array:
    """The angle of (x, y) in (-pi, pi]: atan of min/max halved twice by atan(t) = 2 atan(t / (1 + sqrt(1 + t*t))),
    then an odd series."""
    yy, xx = _as_array(y), _as_array(x)
    if _is_torch(yy) or _is_torch(xx):
        yy, xx = torch.as_tensor(yy), torch.as_tensor(xx)
        ay, ax = yy.abs(), xx.abs()
        big, small, sqrt = torch.maximum(ay, ax), torch.minimum(ay, ax), torch.sqrt
    else:
        ay, ax = np.abs(yy), np.abs(xx)
        big, small, sqrt = np.maximum(ay, ax), np.minimum(ay, ax), np.sqrt
    t = _where(big > 0, small / _where(big > 0, big, 1.0), 0.0 * big)
    for _ in range(2):
        t = t / (1 + sqrt(1 + t * t))
    z = t * t
    angle = 4 * t * _horner(z, _ATAN)
    angle = _where(ay > ax, HALF_PI - angle, angle)
    angle = _where(xx < 0, math.pi - angle, angle)
    return _back(_where(yy < 0, -angle, angle), y)


def mod(x: Array, m: float) -> Array:
    """x modulo m > 0, in [0, m): x - m floor(x / m)."""
    a = _as_array(x)
    return _back(a - m * _floor(a / m), x)


def hypot(a: Array, b: Array) -> Array:
    """sqrt(a*a + b*b) (no overflow guard: the renderer's lengths are small)."""
    s = _as_array(a) * a + _as_array(b) * b
    return _back(torch.sqrt(s) if _is_torch(s) else np.sqrt(s), a)


def sigmoid(x: Tensor) -> Tensor:
    """The logistic function 1 / (1 + e**-x)."""
    return 1 / (1 + exp(-x))


def ipow(x: Tensor, n: int) -> Tensor:
    """x**n for a positive integer n, by repeated squaring (the same multiplications everywhere)."""
    out, base = None, x
    while n:
        if n & 1:
            out = base if out is None else out * base
        n >>= 1
        if n:
            base = base * base
    return out


def tree_sum(x: Tensor, dim: int, keepdim: bool = False) -> Tensor:
    """Sum over ``dim`` by adding halves pairwise: a fixed order, unlike ``Tensor.sum``'s vector-width-dependent one."""
    dim = dim % x.dim()
    y = x.movedim(dim, -1)
    while y.shape[-1] > 1:
        half = y.shape[-1] // 2
        paired = y[..., :half] + y[..., half:2 * half]
        y = torch.cat([paired, y[..., 2 * half:]], dim=-1) if y.shape[-1] % 2 else paired
    y = y[..., 0]
    return y.unsqueeze(dim) if keepdim else y


def spatial_mean(x: Tensor) -> Tensor:
    """Mean over the last two dimensions, kept as size 1 (N, C, H, W) -> (N, C, 1, 1)."""
    return tree_sum(x.flatten(-2), -1)[..., None, None] / (x.shape[-2] * x.shape[-1])


def gaussian_taps(size: int, sigma: float) -> list[float]:
    """A normalised sampled Gaussian of ``size`` taps."""
    offsets = np.arange(size, dtype=np.float64) - (size - 1) / 2
    weights = exp(-(offsets * offsets) / (2 * sigma * sigma))
    total = 0.0
    for w in weights:
        total += float(w)
    return [float(w) / total for w in weights]


def correlate1d(x: Tensor, taps: Sequence[float], dim: int, border: str = "reflect") -> Tensor:
    """Cross-correlate (N, C, H, W) along ``dim`` (-1: width, -2: height) with odd-length ``taps``; the border is
    ``"reflect"``, ``"replicate"`` or ``"constant"`` (zeros), as ``F.pad`` names them."""
    r = len(taps) // 2
    pad = (r, r, 0, 0) if dim == -1 else (0, 0, r, r)
    padded = F.pad(x, pad, mode=border)
    length = x.shape[dim]
    out = None
    for j, w in enumerate(taps):
        if w == 0:
            continue
        term = padded.narrow(dim, j, length) * w
        out = term if out is None else out + term
    return out if out is not None else torch.zeros_like(x)


def gaussian_blur(x: Tensor, size: int, sigma: float) -> Tensor:
    """Separable Gaussian blur of (N, C, H, W), reflected at the border."""
    taps = gaussian_taps(size, sigma)
    return correlate1d(correlate1d(x, taps, -2), taps, -1)


def box_blur3(x: Tensor) -> Tensor:
    """3x3 mean of (N, C, H, W), reflected at the border."""
    third = [1 / 3] * 3
    return correlate1d(correlate1d(x, third, -2), third, -1)


def spatial_gradient(x: Tensor) -> Tensor:
    """Normalised Sobel derivatives of (N, 1, H, W) with replicated borders: (N, 2, H, W), d/dx then d/dy."""
    gx = correlate1d(correlate1d(x, [-0.5, 0.0, 0.5], -1, "replicate"), [0.25, 0.5, 0.25], -2, "replicate")
    gy = correlate1d(correlate1d(x, [-0.5, 0.0, 0.5], -2, "replicate"), [0.25, 0.5, 0.25], -1, "replicate")
    return torch.cat([gx, gy], dim=1)


def motion_kernel(length: int, dx: float, dy: float) -> np.ndarray:
    """A (length, length) kernel of a centred line along (dx, dy), bilinearly splatted and normalised (float64)."""
    norm = math.sqrt(dx * dx + dy * dy)
    ux, uy = (dx / norm, dy / norm) if norm > 0 else (1.0, 0.0)
    kernel = np.zeros((length, length))
    centre = (length - 1) / 2
    for j in range(length):
        t = j - centre
        px, py = centre + t * ux, centre + t * uy
        x0, y0 = math.floor(px), math.floor(py)
        fx, fy = px - x0, py - y0
        for yy, wy in ((y0, 1 - fy), (y0 + 1, fy)):
            for xx, wx in ((x0, 1 - fx), (x0 + 1, fx)):
                if 0 <= yy < length and 0 <= xx < length:
                    kernel[yy, xx] += wy * wx
    total = 0.0
    for w in kernel.ravel():
        total += float(w)
    return kernel / total


def motion_blur(x: Tensor, length: int, dx: float, dy: float) -> Tensor:
    """Blur (N, C, H, W) along the direction (dx, dy) over ``length`` pixels, zeros outside the frame."""
    kernel = motion_kernel(length, dx, dy)
    r = length // 2
    padded = F.pad(x, (r, r, r, r))
    height, width = x.shape[-2:]
    out = torch.zeros_like(x)
    for i in range(length):
        for j in range(length):
            if kernel[i, j] != 0:
                out = out + padded[..., i:i + height, j:j + width] * float(kernel[i, j])
    return out


def _reflect(coord: Tensor, lo: float, hi: float) -> Tensor:
    """Fold coordinates into [lo, hi] by reflecting at both ends (as grid_sample's reflection padding)."""
    span = hi - lo
    if span <= 0:
        return torch.full_like(coord, lo)
    d = (coord - lo).abs()
    flips = torch.floor(d / span)
    extra = d - flips * span
    odd = (flips - 2 * torch.floor(flips * 0.5)) > 0
    return torch.where(odd, hi - extra, lo + extra)


PADDINGS = ("border", "reflect", "reflect-edge")


def sample_bilinear(image: Tensor, x: Tensor, y: Tensor, padding: str = "border") -> Tensor:
    """Sample (1 or N, C, H, W) bilinearly at pixel coordinates ``x``, ``y`` (N, h, w) (pixel centres at integers):
    (N, C, h, w).

    ``padding`` is what lies outside: ``"border"`` repeats the edge pixels; ``"reflect"`` mirrors at the outermost
    pixel centres and ``"reflect-edge"`` at the image edges (grid_sample's reflection with align_corners True and
    False).
    """
    if padding not in PADDINGS:
        raise ValueError(f"padding must be one of {PADDINGS}, got {padding!r}")
    height, width = image.shape[-2:]
    if padding == "reflect":
        x, y = _reflect(x, 0.0, width - 1.0), _reflect(y, 0.0, height - 1.0)
    elif padding == "reflect-edge":
        x, y = _reflect(x, -0.5, width - 0.5), _reflect(y, -0.5, height - 0.5)
    x, y = x.clamp(0, width - 1), y.clamp(0, height - 1)
    x0, y0 = torch.floor(x), torch.floor(y)
    n, h, w = x.shape
    fx, fy = (x - x0).reshape(-1), (y - y0).reshape(-1)
    xi, yi = x0.long().reshape(-1), y0.long().reshape(-1)
    channels = image.shape[1]
    # One row per channel, planar, so that the gathers and the arithmetic run along the n*h*w samples.
    if image.shape[0] == 1:
        flat = image.reshape(channels, height * width)
        top = yi * width + xi
    else:
        flat = image.permute(1, 0, 2, 3).reshape(channels, -1)
        top = (torch.arange(n).repeat_interleave(h * w) * height + yi) * width + xi
    right = (xi < width - 1).long()
    bottom = top + (yi < height - 1).long() * width
    upper = flat.index_select(1, top) * (1 - fx) + flat.index_select(1, top + right) * fx
    lower = flat.index_select(1, bottom) * (1 - fx) + flat.index_select(1, bottom + right) * fx
    return (upper * (1 - fy) + lower * fy).reshape(channels, n, h, w).permute(1, 0, 2, 3)


def _linear_taps(coord: Tensor, size: int) -> tuple[Tensor, Tensor, Tensor]:
    """Index of the left tap, of the right tap and the right tap's weight of clamped 1-D coordinates."""
    coord = coord.clamp(0, size - 1)
    left = torch.floor(coord)
    index = left.long()
    return index, (index + 1).clamp(max=size - 1), coord - left


def sample_axes(image: Tensor, x: Tensor, y: Tensor) -> Tensor:
    """Bilinear samples of (C, H, W) on per-sample axis-aligned grids: columns ``x`` (N, w) by rows ``y`` (N, h)
    (pixel coordinates, edges repeated outside): (N, C, h, w). The same interpolation as ``sample_bilinear`` on
    the full grid (rows first), done as two 1-D passes per sample, which is much cheaper."""
    height, width = image.shape[-2:]
    out = []
    for xs, ys in zip(x, y):
        top, bottom, wy = _linear_taps(ys, height)
        left, right, wx = _linear_taps(xs, width)
        rows = image.index_select(1, top) * (1 - wy)[:, None] + image.index_select(1, bottom) * wy[:, None]
        out.append(rows.index_select(2, left) * (1 - wx) + rows.index_select(2, right) * wx)
    return torch.stack(out)


def _cubic(t: np.ndarray) -> list[np.ndarray]:
    """The four cubic-convolution weights (a = -0.75, as torch's bicubic) of a fractional offset t."""
    a = -0.75

    def near(d: np.ndarray) -> np.ndarray:
        return ((a + 2) * d - (a + 3)) * d * d + 1

    def far(d: np.ndarray) -> np.ndarray:
        return ((a * d - 5 * a) * d + 8 * a) * d - 4 * a

    return [far(t + 1), near(t), near(1 - t), far(2 - t)]


def _resize_axis(x: Tensor, size: int, dim: int, cubic: bool) -> Tensor:
    n = x.shape[dim]
    src = (np.arange(size, dtype=np.float64) + 0.5) * (n / size) - 0.5
    if not cubic:
        src = np.maximum(src, 0.0)
    base = np.floor(src)
    t = src - base
    offsets, weights = ((-1, 0, 1, 2), _cubic(t)) if cubic else ((0, 1), [1 - t, t])
    shape = [1] * x.dim()
    shape[dim] = size
    out = None
    for offset, weight in zip(offsets, weights):
        index = torch.from_numpy(np.clip(base + offset, 0, n - 1).astype(np.int64))
        term = x.index_select(dim, index) * torch.from_numpy(weight.astype(np.float32)).view(shape)
        out = term if out is None else out + term
    return out


def resize(x: Tensor, size: tuple[int, int], mode: str = "bilinear") -> Tensor:
    """Resize (N, C, H, W) to ``size`` (height, width), ``"bilinear"`` or ``"bicubic"``, pixel centres aligned as
    ``F.interpolate(..., align_corners=False)`` does; separable, width first."""
    cubic = mode == "bicubic"
    return _resize_axis(_resize_axis(x, size[1], -1, cubic), size[0], -2, cubic)
