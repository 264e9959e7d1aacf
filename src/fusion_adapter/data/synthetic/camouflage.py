"""Camouflage: a target that wears its own background, so RGB alone barely separates it from the scene.

An opaque target's surface texture is cut from the same scene canvas a little beside where the target
starts (same texture, same scale and lighting, a different place), and its shading is flattened
towards the scene's; a transparent target keeps showing the scene through it but with its optical
cues (bending, tint, rim, highlights, marks) weakened, and its opaque parts wear the cut texture too.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from . import portable as P

if TYPE_CHECKING:
    from .scene import Actor

Tensor = torch.Tensor

#: Range of the camouflage strength: how much of the target's own look is replaced by the background's.
STRENGTH = (0.8, 0.92)


def background_texture(canvas: Tensor, view: Tensor, actor: Actor, offset: tuple[float, float]) -> Tensor:
    """Cut the scene canvas (3, H, W) under the actor's first-frame outline moved by ``offset`` frame pixels.

    Returns a texture (3, S, S) in the actor's object coordinates (u, v in [-1, 1]), as ``_opaque`` samples it.
    """
    sx, sy, angle = float(actor.sx[0]), float(actor.sy[0]), float(actor.angle[0])
    size = int(np.clip(math.ceil(2 * max(sx, sy)), 24, 128))
    steps = (2 * torch.arange(size, dtype=torch.float32) + 1) / size - 1
    v, u = torch.meshgrid(steps, steps, indexing="ij")
    cos, sin = P.cos(angle), P.sin(angle)
    fx = float(actor.cx[0]) + offset[0] + cos * u * sx - sin * v * sy
    fy = float(actor.cy[0]) + offset[1] + sin * u * sx + cos * v * sy
    from .scene import frame_to_canvas

    x, y = frame_to_canvas(view[:1], fx.double(), fy.double())
    return P.sample_bilinear(canvas[None], x.float(), y.float(), "reflect")[0]


def camouflage_target(rng: np.random.Generator, target: Actor, canvas: Tensor, view: Tensor) -> dict[str, Any]:
    """Dress ``target`` in the background (draws only from ``rng``); return what was chosen, for the manifest."""
    strength = float(rng.uniform(*STRENGTH))
    extent = 2 * max(float(target.sx[0]), float(target.sy[0]))
    dx = float(rng.choice([-1, 1]) * rng.uniform(0.8, 1.6) * extent)
    dy = float(rng.uniform(-0.3, 0.3) * extent)
    target.texture = background_texture(canvas, view, target, (dx, dy))[None]
    target.camouflage = strength
    return {"strength": round(strength, 3), "texture_offset_px": [round(dx, 1), round(dy, 1)]}
