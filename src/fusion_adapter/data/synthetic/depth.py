"""Depth maps of synthetic sequences, as a consumer RGB-D sensor (structured light / time of flight) records them.

The scene is a plane (3-6 m, tilted); every object is a rounded surface at its own depth in front of it
(distractors behind the target, the occluder in front, the target at 0.8-2.5 m, nearer when it grows on
screen). The sensor adds noise proportional to depth, loses pixels at depth edges and in random
speckles (0 = no reading), and mostly sees through transparent objects: behind glass it reads the depth
behind, with partial holes and a few returns from the glass surface itself. All randomness comes from one
generator, separate from the RGB renderer's, so the RGB frames do not change when depth is added.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from . import portable as P

Tensor = torch.Tensor

BACKGROUND_MM = (3000.0, 6000.0)  # the scene plane's depth range
TARGET_MM = (800.0, 2500.0)  # the target's depth range
FOCAL_WIDTHS = 1.0  # focal length in frame widths (a 53 degree horizontal field of view)
BULGE = 0.4  # an object's surface comes this many half-sizes nearer at its thickest


@dataclass
class DepthLayer:
    """One rendered object as the depth sensor sees it; tensors are (T, 1, H, W) over the whole frame."""

    role: str  # "distractor", "target" or "occluder"
    silhouette: Tensor  # coverage alpha
    glass: Tensor  # alpha of the transparent body (0 on opaque parts)
    height: Tensor  # thickness 0..1, rounds the surface
    size: np.ndarray  # (T,) half size in pixels


def smooth_field(rng: np.random.Generator, n: int, height: int, width: int, cells: float) -> np.ndarray:
    """Smooth random fields (n, height, width): bilinearly upsampled uniform noise with ``cells`` bumps across."""
    gw, gh = max(2, round(cells)), max(2, round(cells * height / width))
    coarse = torch.from_numpy(rng.random((n, 1, gh, gw), dtype=np.float32))
    return P.resize(coarse, (height, width))[:, 0].numpy()


def wave(rng: np.random.Generator, n: int, amplitude: float) -> np.ndarray:
    """A slow sinusoid over the n frames (random period of 0.8 to 2 sequence lengths and phase)."""
    t = np.arange(n, dtype=np.float64)
    period = rng.uniform(0.8, 2.0) * max(n, 8)
    return amplitude * P.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))


def background_plane(rng: np.random.Generator, n: int, height: int, width: int) -> np.ndarray:
    """A tilted plane (n, height, width) in mm, nearer towards the bottom like a floor seen at an angle."""
    d0 = rng.uniform(3600, 5000) * (1 + wave(rng, n, 0.02))
    gx, gy = rng.uniform(-0.15, 0.15), rng.uniform(-0.3, 0.0)
    xs = (np.arange(width) / width - 0.5)[None, None, :]
    ys = (np.arange(height) / height - 0.5)[None, :, None]
    plane = d0[:, None, None] * (1 + gx * xs + gy * ys)
    return np.clip(plane, *BACKGROUND_MM).astype(np.float32)


def plan_depths(rng: np.random.Generator, layers: list[DepthLayer], n: int, background_min: float) -> list[np.ndarray]:
    """Per-frame depth (mm) of every layer: the target's follows its screen size, the others stay in order."""
    target = next(layer for layer in layers if layer.role == "target")
    ratio = target.size[0] / np.maximum(target.size, 1e-3)
    z_target = np.clip(rng.uniform(900, 2000) * ratio * (1 + wave(rng, n, rng.uniform(0.03, 0.08))), *TARGET_MM)
    out = []
    for layer in layers:
        if layer.role == "target":
            out.append(z_target)
        elif layer.role == "distractor":
            lo, hi = z_target.max() + 150, background_min - 150
            out.append(np.clip(rng.uniform(lo, hi) + wave(rng, n, 40.0), lo, hi))
        else:
            hi = z_target.min() - 150
            out.append(np.full(n, rng.uniform(max(400.0, 0.45 * z_target.min()), hi)))
    return out


def render_depth(rng: np.random.Generator, layers: list[DepthLayer], n: int, height: int,
                 width: int) -> tuple[np.ndarray, dict[str, Any]]:
    """Depth frames (n, height, width) uint16 mm (0 = no reading) of ``layers`` (back to front), and a summary."""
    depth = background_plane(rng, n, height, width)
    background_min = float(depth.min())
    holes = np.zeros(depth.shape, dtype=bool)
    z_target = np.zeros(n)
    for layer, z in zip(layers, plan_depths(rng, layers, n, background_min)):
        if layer.role == "target":
            z_target = z
        inside = layer.silhouette[:, 0].numpy() > 0.5
        glass = inside & (layer.glass[:, 0].numpy() > 0.5)
        opaque = inside & ~glass
        half_mm = layer.size * z / (FOCAL_WIDTHS * width)
        surface = (z[:, None, None] - BULGE * half_mm[:, None, None] * layer.height[:, 0].numpy()).astype(np.float32)
        depth = np.where(opaque, surface, depth)
        holes &= ~opaque
        if glass.any():
            fraction = rng.uniform(0.15, 0.35)
            field = smooth_field(rng, n, height, width, width / 12)
            lost = glass & (field < np.quantile(field[glass], fraction))
            returns = glass & ~lost & (rng.random(depth.shape, dtype=np.float32) < 0.05)
            depth = np.where(returns, surface, depth)
            holes = (holes | lost) & ~returns
    kernel = np.ones((3, 3), np.uint8)
    edges = np.stack([cv2.dilate(d, kernel) - cv2.erode(d, kernel) for d in depth]) > np.maximum(60, 0.03 * depth)
    edge_holes = edges & (rng.random(depth.shape, dtype=np.float32) < 0.5)
    speckle = rng.random(depth.shape, dtype=np.float32) < rng.uniform(0.001, 0.004)
    square = np.ones((2, 2), np.uint8)
    lost = np.stack([cv2.dilate((e | s).astype(np.uint8), square) for e, s in zip(edge_holes, speckle)]) > 0
    noise = rng.uniform(0.003, 0.006)
    noisy = depth * (1 + noise * rng.standard_normal(depth.shape, dtype=np.float32))
    out = np.clip(np.rint(noisy), 1, 65535).astype(np.uint16)
    out[holes | lost] = 0
    info = {"background_mm": [round(background_min), round(float(depth.max()))],
            "target_mm": [round(float(z_target.min())), round(float(z_target.max()))],
            "noise_fraction": round(float(noise), 4), "hole_fraction": round(float((out == 0).mean()), 4)}
    return out, info
