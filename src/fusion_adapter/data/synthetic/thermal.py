"""Thermal infrared and low light: the RGB-T sensor pair of the synthetic benchmark.

The infrared frame is what an uncooled long-wave camera beside the colour camera records: every object at
its own temperature over a background near ambient, the target warm (with a warmer core and a halo around
it, as such cameras show hot objects), some sequences with warm distractors, optics blur, per-pixel noise
and a fixed column pattern, as raw 16-bit counts (``COUNTS_PER_KELVIN`` per kelvin). Glass is opaque to
long-wave infrared, so a transparent object shows its own temperature, not the scene behind it. The infrared
camera sits a few pixels beside the colour camera: its frame is offset by (dx, dy) whole pixels, the
infrared pixel (x + dx, y + dy) seeing the colour pixel (x, y), and the offset is written with the sequence.

Low light dims the colour frames (a night scene amplified by the camera: low gain, washed-out colour, a
cast, sensor noise) and leaves the infrared as it is. All randomness comes from generators of their own, so
the colour frames of a sequence do not change when infrared is added.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..multimodal import register
from . import portable as P
from .depth import DepthLayer, smooth_field, wave

Tensor = torch.Tensor

AMBIENT_C = (12.0, 26.0)  # the scene's temperature range (degrees Celsius)
TARGET_WARMER_C = (8.0, 16.0)  # how much warmer than the scene the target's surface is
COUNTS_PER_KELVIN = 40.0  # raw counts: round(COUNTS_PER_KELVIN * (T + 273.15)), e.g. 11526 at 15 C
WARM_DISTRACTOR_PROBABILITY = 0.4  # share of sequences whose distractors are warm too
#: Largest RGB-to-infrared offset, as a fraction of the frame width (4 px at 160 px).
OFFSET_FRACTION = 0.025


def counts(celsius: np.ndarray) -> np.ndarray:
    """Temperatures as the camera's raw 16-bit counts."""
    return np.clip(np.rint(COUNTS_PER_KELVIN * (celsius + 273.15)), 0, 65535).astype(np.uint16)


def render_thermal(rng: np.random.Generator, layers: list[DepthLayer], n: int, height: int,
                   width: int) -> tuple[np.ndarray, dict[str, Any]]:
    """Infrared frames (n, height, width) uint16 counts of ``layers`` (back to front), offset from the colour
    camera, and what was chosen (temperatures, warm distractors, noise, ``offset_px``)."""
    ambient = rng.uniform(*AMBIENT_C)
    scene = ambient + 3.0 * (smooth_field(rng, 1, height, width, width / 40)[0] - 0.5)  # walls, floor, sky, shade
    tilt = rng.uniform(-1.5, 1.5) * (np.arange(height, dtype=np.float32) / height - 0.5)[:, None]
    drift = wave(rng, n, rng.uniform(0.1, 0.4))
    field = torch.from_numpy((scene + tilt).astype(np.float32))[None].repeat(n, 1, 1) + torch.from_numpy(
        drift.astype(np.float32))[:, None, None]
    warm_distractors = bool(rng.random() < WARM_DISTRACTOR_PROBABILITY)
    target_c = ambient + rng.uniform(*TARGET_WARMER_C)
    core = rng.uniform(1.0, 3.0)
    halo = torch.zeros(n, height, width)
    temperatures = []
    for layer in layers:
        alpha = layer.silhouette[:, 0]
        if layer.role == "target":
            celsius = target_c
            surface = celsius + core * layer.height[:, 0] + torch.from_numpy(
                wave(rng, n, 0.3).astype(np.float32))[:, None, None]
            halo = alpha * (surface - field)  # the target's heat above what it covers, the source of its halo
        else:  # a warm distractor, or near the scene's temperature (ordinary objects, the occluder)
            warm = layer.role == "distractor" and warm_distractors and rng.random() < 0.8
            celsius = target_c + rng.uniform(-3.0, 1.0) if warm else ambient + rng.uniform(-2.5, 2.5)
            surface = torch.full_like(alpha, float(celsius))
        temperatures.append({"role": layer.role, "celsius": round(float(celsius), 2)})
        field = field * (1 - alpha) + surface * alpha
        if layer.role != "target":
            halo = halo * (1 - alpha)  # what covers the target covers its halo's source too
    glow = rng.uniform(0.2, 0.35)
    spread = 2 * round(float(rng.uniform(2.0, 3.5))) + 1
    field = field + glow * P.gaussian_blur(halo[:, None], 4 * spread + 1, spread)[:, 0]
    field = P.gaussian_blur(field[:, None], 5, 0.7)[:, 0]
    netd = rng.uniform(0.05, 0.12)
    columns = rng.normal(0.0, rng.uniform(0.03, 0.08), width).astype(np.float32)
    noisy = field.numpy() + columns[None, None] + netd * rng.standard_normal(field.shape, dtype=np.float32)
    limit = max(1, round(OFFSET_FRACTION * width))
    dx, dy = (int(v) for v in rng.integers(-limit, limit + 1, size=2))
    frames = np.stack([register(frame, (-dx, -dy)) for frame in counts(noisy)])
    info = {"ambient_c": round(float(ambient), 2), "target_c": round(float(target_c), 2),
            "warm_distractors": warm_distractors, "objects": temperatures, "netd_c": round(float(netd), 3),
            "halo": {"strength": round(float(glow), 3), "sigma_px": spread}, "offset_px": [dx, dy]}
    return frames, info


def low_light(rng: np.random.Generator, image: Tensor) -> tuple[Tensor, dict[str, Any]]:
    """Colour frames (n, 3, H, W) in [0, 1] as a camera records them at night: dimmed, colour washed out towards
    grey with a cast, and noise that the low signal leaves visible; and what was chosen."""
    n = image.shape[0]
    gain = rng.uniform(0.12, 0.25)
    flicker = 1 + rng.uniform(0.0, 0.04) * P.sin(np.arange(n) * rng.uniform(0.3, 1.2))
    washed = rng.uniform(0.3, 0.6)
    cast = 1 + rng.uniform(-0.15, 0.15, 3)
    sigma = rng.uniform(0.015, 0.03)
    grey = P.tree_sum(image * torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1), 1, keepdim=True)
    dim = (image * (1 - washed) + grey * washed) * torch.from_numpy(cast.astype(np.float32)).view(1, 3, 1, 1)
    dim = dim * torch.from_numpy((gain * flicker).astype(np.float32)).view(n, 1, 1, 1)
    noise = torch.from_numpy(rng.standard_normal(tuple(image.shape), dtype=np.float32))
    out = dim + noise * (sigma * torch.sqrt(dim.clamp(min=0) / gain + 0.05))
    info = {"gain": round(float(gain), 3), "washed_out": round(float(washed), 3),
            "cast": [round(float(c), 3) for c in cast], "noise": round(float(sigma), 4)}
    return out, info
