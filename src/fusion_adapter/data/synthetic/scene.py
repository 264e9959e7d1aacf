"""Render one synthetic tracking sequence (all frames at once, as batched tensors) and label it.

A sequence is planned first (which attributes to aim for, trajectories, lighting, occluder,
distractors), then rendered back to front: camera view of a procedural scene, distractors, the
target, the occluder, illumination, motion blur, sensor noise. The 12 TOTB attributes are then
measured from what was generated (boxes, occlusion fractions, light gains, blur lengths), so a
label never claims something the frames do not show.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ...errors import FusionAdapterError
from ..sequence import ATTRIBUTES
from . import portable as P
from .backgrounds import make_scene, object_texture, wood
from .camouflage import camouflage_target
from .depth import DepthLayer, render_depth
from .shapes import OPAQUE_FAMILIES, TRANSPARENT_FAMILIES, ShapeFamily, pole
from .thermal import low_light, render_thermal

Tensor = torch.Tensor

TRANSPARENT_CLASSES: tuple[str, ...] = tuple(TRANSPARENT_FAMILIES)
OPAQUE_CLASSES: tuple[str, ...] = tuple(OPAQUE_FAMILIES)

#: Thresholds that turn measured quantities into attribute labels (see docs/synthetic.md).
THRESHOLDS: dict[str, float] = {
    "sv_area_ratio": 2.0,  # SV: box area / first-frame area outside [1/2, 2] (LaSOT)
    "arc_ratio": 2.0,  # ARC: aspect ratio / first-frame aspect ratio outside [1/2, 2] (LaSOT)
    "fm_fraction": 0.5,  # FM: centre moves more than 50% of the box size between frames (LaSOT)
    "lr_fraction": 1000 / (640 * 480),  # LR: box smaller than 1000 px of a 640x480 frame (LaSOT's rule)
    "rot_degrees": 30.0,  # ROT: in-plane rotation range of a non-symmetric object
    "iv_gain_ratio": 1.5,  # IV: brightest / darkest global light gain
    "mb_width_fraction": 0.03,  # MB: motion-blur kernel at least 3% of the frame width
    "def_amplitude": 0.05,  # DEF: non-rigid outline deformation amplitude (fraction of size)
    "poc_fraction": 0.2,  # POC: at least 20% of the target's silhouette hidden by the occluder
    "foc_fraction": 0.95,  # FOC / full_occlusion.txt: at least 95% hidden
    "ov_fraction": 0.02,  # OV / out_of_view.txt: less than 2% of the silhouette inside the frame
    "bc_near_sizes": 2.0,  # BC: a look-alike distractor within 2 target sizes ...
    "bc_near_frames": 0.3,  # ... in at least 30% of the frames (or a cluttered scene)
}

PLAN_PROBABILITY: dict[str, float] = {
    "IV": 0.3, "POC": 0.35, "DEF": 0.5, "MB": 0.25, "ROT": 0.45, "BC": 0.35, "SV": 0.4, "FOC": 0.2,
    "FM": 0.25, "OV": 0.2, "LR": 0.08, "ARC": 0.2,
}


@dataclass
class RenderedSequence:
    """A rendered sequence: RGB frames, masks, TOTB annotations and what was generated."""

    frames: np.ndarray  # (T, H, W, 3) uint8 RGB
    masks: np.ndarray  # (T, H, W) uint8, 255 on the target's visible transparent body
    boxes: np.ndarray  # (T, 4) x, y, w, h, 1-based pixel-inclusive
    full_occlusion: np.ndarray  # (T,) bool
    out_of_view: np.ndarray  # (T,) bool
    attributes: dict[str, bool]
    info: dict[str, Any] = field(default_factory=dict)
    target_masks: np.ndarray | None = None  # (T, H, W) uint8, 255 on the target's whole visible silhouette
    depth: np.ndarray | None = None  # (T, H, W) uint16 millimetres, 0 = no reading (only when asked for)
    infrared: np.ndarray | None = None  # (T, H, W) uint16 raw counts, offset by info["thermal"]["offset_px"]


@dataclass
class Actor:
    """An object on screen: its shape family, material and per-frame pose."""

    family: ShapeFamily
    glass: bool
    cx: np.ndarray
    cy: np.ndarray
    angle: np.ndarray
    sx: np.ndarray
    sy: np.ndarray
    phase: np.ndarray
    deform: float = 0.0
    liquid: float = 2.0
    accent: tuple[float, float, float] = (0.2, 0.2, 0.22)
    texture: Tensor | None = None
    camouflage: float = 0.0  # 0: ordinary; >0: wears the background (texture from the scene, cues weakened)


def smoothstep(t: np.ndarray, a: float, b: float) -> np.ndarray:
    """0 before frame a, 1 after frame b, a smooth S-curve between."""
    x = np.clip((t - a) / max(b - a, 1e-6), 0, 1)
    return x * x * (3 - 2 * x)


def _odd(x: float) -> int:
    n = int(round(x))
    return n if n % 2 == 1 else n + 1


def _window(rng: np.random.Generator, n: int, start: tuple[float, float],
            length: tuple[float, float]) -> tuple[int, int]:
    a = int(rng.uniform(*start) * n)
    b = a + max(2, int(rng.uniform(*length) * n))
    return max(1, a), min(n - 1, b)


def _t(x: np.ndarray) -> Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float32)).view(-1, 1, 1, 1)


def _sdf_pixels(sdf: Tensor) -> tuple[Tensor, Tensor]:
    grad = P.spatial_gradient(sdf)
    mag = torch.sqrt(grad[:, :1] ** 2 + grad[:, 1:] ** 2).clamp(min=1e-3)
    return sdf / mag, grad / mag


def _window_of(actor: Actor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """Per-frame top-left corners and a common size of crops that contain the actor (clamped to the frame)."""
    c, s = np.abs(P.cos(actor.angle)), np.abs(P.sin(actor.angle))
    reach_x = 1.15 * (c * actor.sx + s * actor.sy) + 4
    reach_y = 1.15 * (s * actor.sx + c * actor.sy) + 4
    size_w = min(width, int(np.ceil(2 * reach_x.max())))
    size_h = min(height, int(np.ceil(2 * reach_y.max())))
    x0 = np.clip(np.round(actor.cx - size_w / 2), 0, width - size_w).astype(np.int64)
    y0 = np.clip(np.round(actor.cy - size_h / 2), 0, height - size_h).astype(np.int64)
    rows = torch.from_numpy(y0)[:, None] + torch.arange(size_h)[None]
    cols = torch.from_numpy(x0)[:, None] + torch.arange(size_w)[None]
    return rows, cols


def render_actor(image: Tensor, actor: Actor,
                 fields: dict[str, Tensor] | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Composite one actor into ``image`` (T, 3, H, W) in place; return it, its silhouette and transparent alpha.

    Only a crop that follows the actor is computed (cheap for small objects); refraction samples the whole frame.
    A ``fields`` dict receives the actor's thickness field over the whole frame (key ``height``, for depth).
    """
    n, _, height, width = image.shape
    rows, cols = _window_of(actor, width, height)
    ti = torch.arange(n)[:, None, None]
    index = (ti, slice(None), rows[:, :, None], cols[:, None, :])
    patch = image[index].permute(0, 3, 1, 2)
    xs = cols[:, None, None, :].float()
    ys = rows[:, None, :, None].float()
    cx, cy, ang, sx, sy = (_t(a) for a in (actor.cx, actor.cy, actor.angle, actor.sx, actor.sy))
    cos, sin = P.cos(ang), P.sin(ang)
    dx, dy = xs - cx, ys - cy
    u = (cos * dx + sin * dy) / sx
    v = (-sin * dx + cos * dy) / sy
    ctx = {"phase": _t(actor.phase), "deform": torch.tensor(actor.deform), "liquid": actor.liquid,
           "accent": torch.tensor(actor.accent)}
    shape = actor.family.fn(u, v, ctx)
    sdf_px, normal = _sdf_pixels(shape.sdf.expand_as(u).contiguous())
    alpha = (0.5 - sdf_px).clamp(0, 1)
    height_field = shape.height.expand_as(u).contiguous()
    size = torch.sqrt(sx * sy)
    hgrad = P.spatial_gradient(height_field) * size
    light = torch.tensor([-0.55, -0.75]).view(1, 2, 1, 1)
    facing = P.tree_sum(normal * light, 1, keepdim=True).clamp(0, 1)
    if actor.glass:
        patch = _glass(image, patch, actor, shape, alpha, sdf_px, height_field, hgrad, facing, (xs, ys),
                       (cos, sin, sx, sy, size))
        body = alpha
    else:
        patch = _opaque(patch, actor, u, v, alpha, hgrad)
        body = torch.zeros_like(alpha)
    if shape.opaque_alpha is not None:
        oa = P.box_blur3(shape.opaque_alpha.expand_as(u).contiguous()) * (alpha > 0)
        shade = 1.0 - 0.25 * torch.sqrt(hgrad[:, :1] ** 2 + hgrad[:, 1:] ** 2).clamp(0, 1)
        rgb = shape.opaque_rgb.expand(n, 3, -1, -1) if shape.opaque_rgb.shape[-1] == 1 else shape.opaque_rgb
        if actor.camouflage:
            rgb = rgb * (1 - actor.camouflage) + _texture_at(actor, u, v) * actor.camouflage
            shade = 1 + (1 - actor.camouflage) * (shade - 1)
        patch = patch * (1 - oa) + (rgb * shade).clamp(0, 1) * oa
        body = body * (1 - oa)
        alpha = torch.maximum(alpha, oa)
    image[index] = patch.permute(0, 2, 3, 1)
    silhouette = torch.zeros(n, 1, height, width)
    transparent = torch.zeros(n, 1, height, width)
    silhouette[index] = alpha.permute(0, 2, 3, 1)
    transparent[index] = body.permute(0, 2, 3, 1)
    if fields is not None:
        thickness = torch.zeros(n, 1, height, width)
        thickness[index] = (height_field * (alpha > 0)).permute(0, 2, 3, 1)
        fields["height"] = thickness
    return image, silhouette, transparent


def _glass(image: Tensor, patch: Tensor, actor: Actor, shape: Any, alpha: Tensor, sdf_px: Tensor,
           height: Tensor, hgrad: Tensor, facing: Tensor, grid: tuple[Tensor, Tensor],
           pose: tuple[Tensor, ...]) -> Tensor:
    xs, ys = grid
    cos, sin, sx, sy, size = pose
    fam = actor.family
    disp = -0.3 * fam.refraction * size * hgrad
    norm = torch.sqrt(disp[:, :1] ** 2 + disp[:, 1:] ** 2).clamp(min=1e-3)
    disp = disp * (0.45 * size / norm).clamp(max=1)
    if shape.lens is not None:
        a, b = shape.lens[0] * sx, shape.lens[1] * sy
        disp = disp + torch.cat([cos * a - sin * b, sin * a + cos * b], dim=1)
    disp = disp * (alpha > 0)
    camo = actor.camouflage
    keep = 1 - camo  # a camouflaged glass shows its optical cues (bending, tint, rim, highlights) this much
    if camo:
        disp = disp * keep
    seen = P.sample_bilinear(image, (xs + disp[:, :1])[:, 0], (ys + disp[:, 1:])[:, 0], "reflect")
    blurred = P.gaussian_blur(seen, 5, 0.9)
    seen = blurred * keep + seen * camo if camo else blurred
    tint = torch.tensor(fam.tint).view(1, 3, 1, 1)
    if shape.tint is not None:
        tint = tint * shape.tint
    if camo:
        tint = 1 + (tint - 1) * keep
    glass = seen * tint * P.exp(-(fam.absorb * keep if camo else fam.absorb) * height)
    edge = (1 - height).clamp(0, 1) ** 3
    if camo:
        edge = edge * keep
    env = P.spatial_mean(patch) * 0.5 + 0.5
    glass = glass * (1 - 0.35 * edge) + env * 0.3 * edge
    dark = P.exp(-(((sdf_px + 2.6) / 1.4) ** 2))
    glass = glass * (1 - 0.35 * (dark * keep if camo else dark))
    rim = P.exp(-(((sdf_px + 0.9) / 0.75) ** 2)) * (0.35 + 0.65 * facing) * fam.rim
    glass = glass + (rim * keep if camo else rim)
    if shape.highlight is not None:
        glass = glass + 0.85 * shape.highlight.clamp(0, 1) * (keep if camo else 1)
    if shape.marks is not None:
        marks = shape.marks * keep if camo else shape.marks
        glass = glass * (1 - 0.5 * marks) + 0.95 * 0.5 * marks
    return patch * (1 - alpha) + glass.clamp(0, 1) * alpha


def _texture_at(actor: Actor, u: Tensor, v: Tensor) -> Tensor:
    """The actor's surface texture at object coordinates (u, v): (T, 3, H, W)."""
    size = actor.texture.shape[-1]
    x, y = (((c.clamp(-1.5, 1.5) + 1) * size - 1) / 2 for c in (u[:, 0], v[:, 0]))
    return P.sample_bilinear(actor.texture, x, y, "reflect-edge")


def _opaque(patch: Tensor, actor: Actor, u: Tensor, v: Tensor, alpha: Tensor, hgrad: Tensor) -> Tensor:
    color = _texture_at(actor, u, v)
    n = torch.cat([-1.2 * hgrad, torch.ones_like(u)], dim=1)
    n = n / torch.sqrt(P.tree_sum(n * n, 1, keepdim=True))
    light = torch.tensor(OPAQUE_LIGHT).view(1, 3, 1, 1)
    half = torch.tensor(OPAQUE_HALF).view(1, 3, 1, 1)
    diffuse = 0.35 + 0.75 * P.tree_sum(n * light, 1, keepdim=True).clamp(min=0)
    spec = P.ipow(P.tree_sum(n * half, 1, keepdim=True).clamp(min=0), 24) * 0.45
    if actor.camouflage:  # flatten the shading towards the scene's own lighting (1 where the surface faces us)
        flat = 0.35 + 0.75 * float(light[0, 2, 0, 0])
        diffuse = 1 + (1 - actor.camouflage) * (diffuse / flat - 1)
        spec = spec * (1 - actor.camouflage)
    return patch * (1 - alpha) + (color * diffuse + spec).clamp(0, 1) * alpha


def _unit(vector: tuple[float, ...]) -> tuple[float, ...]:
    norm = math.sqrt(sum(c * c for c in vector))
    return tuple(c / norm for c in vector)


#: The opaque surfaces' light direction and its half vector with the view direction (0, 0, 1), unit length.
OPAQUE_LIGHT = _unit((-0.5, -0.6, 0.62))
OPAQUE_HALF = _unit(tuple(c + v for c, v in zip(OPAQUE_LIGHT, (0.0, 0.0, 1.0))))


def _half_sizes(family: ShapeFamily, half: float) -> tuple[float, float]:
    if family.aspect < 1:
        return half * family.aspect, half
    return half, half / family.aspect


def _path(rng: np.random.Generator, n: int, lo: float, hi: float, speed: float) -> np.ndarray:
    t = np.arange(n, dtype=np.float64)
    span = hi - lo
    start = rng.uniform(lo + 0.3 * span, hi - 0.3 * span) if span > 0 else lo
    path = start + rng.uniform(-1, 1) * speed * t
    for _ in range(2):
        period = rng.uniform(0.6, 2.0) * max(n, 8)
        path = path + rng.uniform(0.05, 0.25) * span * P.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))
    path = path - path[0] + start
    return path


def _fold(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    span = np.maximum(hi - lo, 1e-6)
    y = np.mod(x - lo, 2 * span)
    return lo + np.where(y > span, 2 * span - y, y)


def plan_target(rng: np.random.Generator, family: ShapeFamily, n: int, width: int, height: int,
                plan: dict[str, bool]) -> tuple[Actor, dict[str, Any]]:
    """Choose the target's trajectory, scale, aspect, rotation and deformation for the planned attributes."""
    t = np.arange(n, dtype=np.float64)
    small = min(width, height)
    if plan["LR"]:
        area = THRESHOLDS["lr_fraction"] * width * height * rng.uniform(1.8, 2.8)
        half = math.sqrt(area / 0.7 * min(family.aspect, 1 / family.aspect)) / 2
    else:
        half = rng.uniform(0.15, 0.25) * small
    sx0, sy0 = _half_sizes(family, half)
    if plan["LR"]:
        final = THRESHOLDS["lr_fraction"] * width * height * rng.uniform(0.6, 0.85)
        a, b = _window(rng, n, (0.15, 0.4), (0.2, 0.4))
        scale = P.exp(0.5 * P.log(final / area) * smoothstep(t, a, b))
    elif plan["SV"]:
        ratio = rng.uniform(1.6, 2.1)
        a, b = _window(rng, n, (0.1, 0.4), (0.3, 0.5))
        scale = P.exp(rng.choice([-1, 1]) * P.log(ratio) * smoothstep(t, a, b))
    else:
        scale = 1 + rng.uniform(0.02, 0.08) * P.sin(2 * np.pi * t / max(n, 8) * rng.uniform(0.5, 1.5))
    if plan["ARC"] and (family.deformable or not family.symmetric):
        ratio = rng.uniform(2.3, 2.8)
        a, b = _window(rng, n, (0.15, 0.45), (0.25, 0.45))
        m = P.exp(rng.choice([-1, 1]) * P.log(ratio) * smoothstep(t, a, b))
    else:
        m = np.ones(n)
    sx, sy = sx0 * scale * np.sqrt(m), sy0 * scale / np.sqrt(m)
    angle0 = rng.normal(0, 0.12)
    if plan["ROT"] and not family.symmetric:
        total = rng.choice([-1, 1]) * math.radians(rng.uniform(50, 160))
        a, b = _window(rng, n, (0.05, 0.35), (0.35, 0.6))
        angle = angle0 + total * smoothstep(t, a, b)
    else:
        angle = angle0 + math.radians(rng.uniform(2, 6)) * P.sin(t * rng.uniform(0.1, 0.3))
    reach = np.maximum(sx, sy) * 1.05
    speed = rng.uniform(0.2, 1.2) * width / 224
    lo_x, hi_x = reach + 1, width - reach - 1
    lo_y, hi_y = reach + 1, height - reach - 1
    cx = _fold(_path(rng, n, float(lo_x.min()), float(hi_x.max()), speed), np.minimum(lo_x, width / 2),
               np.maximum(hi_x, width / 2))
    cy = _fold(_path(rng, n, float(lo_y.min()), float(hi_y.max()), speed * 0.6), np.minimum(lo_y, height / 2),
               np.maximum(hi_y, height / 2))
    cx = cx - cx[0] + (np.clip(cx[0], lo_x[0], hi_x[0]) if lo_x[0] < hi_x[0] else width / 2)
    cy = cy - cy[0] + (np.clip(cy[0], lo_y[0], hi_y[0]) if lo_y[0] < hi_y[0] else height / 2)
    cx = _fold(cx, np.minimum(lo_x, width / 2), np.maximum(hi_x, width / 2))
    cy = _fold(cy, np.minimum(lo_y, height / 2), np.maximum(hi_y, height / 2))
    windows: dict[str, tuple[int, int]] = {}
    first_half = rng.random() < 0.5
    if plan["OV"]:
        a = int(n * rng.uniform(0.2, 0.3) + (0 if first_half else n * 0.4))
        out_len, stay, back = (max(2, int(n * rng.uniform(0.06, 0.1))) for _ in range(3))
        a, b = max(1, min(a, n - 3)), min(n - 1, a + out_len + stay + back)
        bump = smoothstep(t, a, a + out_len) * (1 - smoothstep(t, a + out_len + stay, b))
        side = int(np.argmin([cx[a], width - cx[a], cy[a], height - cy[a]]))
        beyond = reach * 1.6 + 2
        if side < 2:
            cx = cx + bump * (np.where(side == 0, -beyond, width + beyond) - cx)
        else:
            cy = cy + bump * (np.where(side == 2, -beyond, height + beyond) - cy)
        windows["OV"] = (a, b)
    if plan["FM"]:
        a, b = _window(rng, n, (0.3, 0.7), (0.08, 0.16))
        step = 0.8 * 2 * np.sqrt(sx * sy) * 0.9
        direction = rng.uniform(0, 2 * np.pi)
        zig = np.where((t >= a) & (t <= b), np.where(t % 2 == 0, 0.5, -0.5), 0.0) * step
        cx, cy = cx + zig * P.cos(direction), cy + zig * P.sin(direction)
        windows["FM"] = (a, b)
    deform = 0.0
    if family.deformable and (plan["DEF"] or family is TRANSPARENT_FAMILIES["WubbleBubble"]):
        deform = rng.uniform(0.07, 0.13)
    phase = t * rng.uniform(0.25, 0.6) + rng.uniform(0, 2 * np.pi)
    actor = Actor(family, True, cx, cy, angle, sx, sy, phase, deform=deform, liquid=float(rng.uniform(-0.2, 0.6))
                  if rng.random() < 0.6 else 2.0, accent=tuple(float(c) for c in rng.uniform(0.1, 0.6, 3)))
    return actor, {"windows": windows, "ov_first_half": first_half}


def plan_occluder(rng: np.random.Generator, target: Actor, n: int, width: int, height: int, full: bool,
                  avoid_first_half: bool | None) -> Actor:
    """A textured post or bar that slides over the target, covering it fully (FOC) or partly (POC)."""
    t = np.arange(n, dtype=np.float64)
    if avoid_first_half is None:
        start = (0.2, 0.6)
    else:
        start = (0.55, 0.65) if avoid_first_half else (0.15, 0.25)
    a = max(1, int(rng.uniform(*start) * n))
    vertical = rng.random() < 0.7
    centre = target.cx if vertical else target.cy
    reach = np.maximum(target.sx, target.sy) * 1.1
    r = float(reach[a:].max()) if a < n else float(reach.max())
    half_w = r * rng.uniform(1.15, 1.4) + 2 if full else r * rng.uniform(0.3, 0.6)
    gap = half_w + r + 3
    sweep = max(3, int(n * rng.uniform(0.08, 0.14)))
    hold = max(2, int(n * rng.uniform(0.08, 0.15))) if full else 0
    side = rng.choice([-1, 1])
    speed = 2 * gap / sweep
    if full:
        offset = np.where(t < a, gap + speed * (a - t), np.where(
            t < a + sweep, gap * (1 - smoothstep(t, a, a + sweep)), np.where(
                t < a + sweep + hold, 0.0, -gap * smoothstep(t, a + sweep + hold, a + 2 * sweep + hold)
                - speed * np.clip(t - a - 2 * sweep - hold, 0, None))))
    else:
        offset = gap - speed * (t - a)
    offset = offset * side
    length = (height if vertical else width) * 0.75
    pos = centre + offset
    tilt = rng.normal(0, 0.05)
    if vertical:
        cx, cy, ang = pos, np.full(n, height / 2), np.full(n, tilt)
    else:
        cx, cy, ang = np.full(n, width / 2), pos, np.full(n, np.pi / 2 + tilt)
    texture = wood(rng, 48, 48) if rng.random() < 0.5 else object_texture(rng, 48)
    family = ShapeFamily(pole, aspect=1.0)
    return Actor(family, False, cx, cy, ang, np.full(n, half_w), np.full(n, length), np.zeros(n),
                 texture=texture[None])


def plan_distractors(rng: np.random.Generator, target: Actor, target_class: str, n: int, width: int, height: int,
                     near: bool, glass_target: bool) -> tuple[list[Actor], list[dict[str, Any]]]:
    """Look-alikes and other objects, behind the target; with ``near`` at least one look-alike stays close."""
    count = int(rng.integers(1, 3)) + (1 if near else 0) if near or rng.random() < 0.6 else 0
    actors, infos = [], []
    families = TRANSPARENT_FAMILIES if glass_target else OPAQUE_FAMILIES
    t = np.arange(n, dtype=np.float64)
    size = np.sqrt(target.sx * target.sy)
    for i in range(count):
        lookalike = (near and i == 0) or rng.random() < 0.5
        name = target_class if lookalike else str(rng.choice(list(TRANSPARENT_FAMILIES) + list(OPAQUE_FAMILIES)))
        family = families[name] if lookalike else (TRANSPARENT_FAMILIES.get(name) or OPAQUE_FAMILIES[name])
        if lookalike:
            glass = glass_target and rng.random() < 0.6
        else:
            glass = name in TRANSPARENT_FAMILIES
        half = float(np.sqrt(target.sx[0] * target.sy[0])) * rng.uniform(0.7, 1.2)
        sx, sy = _half_sizes(family, half)
        if near and i == 0:
            radius = size * rng.uniform(1.3, 2.0)
            w = rng.uniform(0.03, 0.08) * rng.choice([-1, 1])
            ph = rng.uniform(0, 2 * np.pi)
            cx, cy = target.cx + radius * P.cos(w * t + ph) * 1.2, target.cy + radius * P.sin(w * t + ph) * 0.7
        else:
            cx = _path(rng, n, sx, width - sx, rng.uniform(0.2, 1.0))
            cy = _path(rng, n, sy, height - sy, 0.3)
            cx[0] = (cx[0] + width / 2) % width
        angle = rng.normal(0, 0.2) + P.sin(t * rng.uniform(0.02, 0.1)) * rng.uniform(0, 0.3)
        actors.append(Actor(family, glass, cx, cy, angle, np.full(n, sx), np.full(n, sy),
                            t * 0.3 + rng.uniform(0, 6), deform=0.08 if family.deformable else 0.0,
                            liquid=float(rng.uniform(-0.2, 0.6)), texture=object_texture(rng)[None]))
        infos.append({"class": name, "material": "glass" if glass else "opaque", "lookalike": bool(lookalike),
                      "near": bool(near and i == 0)})
    return actors, infos


def plan_lighting(rng: np.random.Generator, n: int, iv: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Global light gain and colour cast per frame, and a drifting light direction for the spatial falloff."""
    t = np.arange(n, dtype=np.float64)
    if iv:
        a, b = _window(rng, n, (0.15, 0.5), (0.1, 0.2))
        level = rng.uniform(0.38, 0.6) if rng.random() < 0.6 else rng.uniform(1.55, 1.8)
        back = rng.random() < 0.6
        c, d = b + max(2, n // 8), b + max(4, n // 4)
        curve = smoothstep(t, a, b) * (1 - smoothstep(t, c, d) if back else 1)
        gain = 1 + (level - 1) * curve
        cast = np.outer(curve, rng.uniform(-0.15, 0.15, 3))
    else:
        gain = 1 + rng.uniform(0.0, 0.03) * P.sin(t * rng.uniform(0.05, 0.2))
        cast = np.zeros((n, 3))
    base = rng.uniform(0.9, 1.1)
    drift = rng.uniform(0, 2 * np.pi) + (t * rng.uniform(0.02, 0.08) if iv else 0.0 * t)
    return gain * base, cast, drift


def plan_blur(rng: np.random.Generator, n: int, width: int, mb: bool, fm_window: tuple[int, int] | None,
              actor: Actor) -> tuple[np.ndarray, np.ndarray]:
    """Motion-blur kernel length (odd pixels, 1 = none) and direction (dx, dy) per frame: along the target's own
    motion in a fast-motion burst, a random one in a camera-shake burst."""
    length = np.ones(n, dtype=np.int64)
    direction = np.tile([1.0, 0.0], (n, 1))
    minimum = _odd(max(3.0, THRESHOLDS["mb_width_fraction"] * width))
    if fm_window is not None:
        a, b = fm_window
        speed = P.hypot(np.diff(actor.cx, prepend=actor.cx[0]), np.diff(actor.cy, prepend=actor.cy[0]))
        for i in range(a, b + 1):
            length[i] = max(1, min(_odd(0.25 * speed[i]), minimum - 2))
            direction[i] = actor.cx[i] - actor.cx[i - 1], actor.cy[i] - actor.cy[i - 1]
    if mb:
        for _ in range(int(rng.integers(1, 3))):
            a, b = _window(rng, n, (0.1, 0.8), (0.06, 0.15))
            length[a:b + 1] = _odd(rng.uniform(1.0, 2.0) * minimum)
            angle = math.radians(rng.uniform(0, 180))
            direction[a:b + 1] = P.cos(angle), P.sin(angle)
    return length, direction


def camera(rng: np.random.Generator, n: int, width: int, height: int, cw: int, ch: int) -> Tensor:
    """Affine matrices (n, 2, 3) mapping the scene canvas to frames: a slow pan and a gentle zoom (no rotation)."""
    t = np.arange(n, dtype=np.float64)
    zoom = 1 + rng.uniform(0.0, 0.12) * smoothstep(t, 0, n - 1) * rng.choice([0, 1])
    room_x, room_y = cw - width / zoom, ch - height / zoom
    fx, fy = rng.uniform(0.1, 0.9), rng.uniform(0.1, 0.9)
    px = fx + rng.uniform(-0.3, 0.3) * t / max(n, 1) + 0.04 * P.sin(t * rng.uniform(0.05, 0.15))
    py = fy + 0.03 * P.sin(t * rng.uniform(0.05, 0.15) + 1)
    ox, oy = np.clip(px, 0, 1) * room_x, np.clip(py, 0, 1) * room_y
    m = np.zeros((n, 2, 3), dtype=np.float32)
    m[:, 0, 0] = m[:, 1, 1] = zoom
    m[:, 0, 2], m[:, 1, 2] = -zoom * ox, -zoom * oy
    return torch.from_numpy(m)


def frame_to_canvas(view: Tensor, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """Canvas coordinates of frame pixels (x, y) (float64, broadcasting against (n, 1, 1)) under ``camera``'s
    zoom-and-pan matrices ``view`` (n, 2, 3), which have no rotation or shear."""
    m = view.double()[:, :, :, None, None]
    return (x - m[:, 0, 2]) / m[:, 0, 0], (y - m[:, 1, 2]) / m[:, 1, 1]


def camera_axes(view: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """The canvas columns (n, width) and rows (n, height) that the camera shows in each frame."""
    xs, _ = frame_to_canvas(view, torch.arange(width, dtype=torch.float64).view(1, 1, width), torch.zeros(1))
    _, ys = frame_to_canvas(view, torch.zeros(1), torch.arange(height, dtype=torch.float64).view(1, 1, height))
    return xs[:, 0].float(), ys[:, 0].float()


def _boxes(mask: Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Tight 1-based boxes (T, 4) of a boolean mask (T, H, W), and whether each frame has any pixel."""
    t, h, w = mask.shape
    cols, rows = mask.any(1), mask.any(2)
    ix, iy = torch.arange(w), torch.arange(h)
    x0 = torch.where(cols, ix, w).min(1).values
    x1 = torch.where(cols, ix, -1).max(1).values
    y0 = torch.where(rows, iy, h).min(1).values
    y1 = torch.where(rows, iy, -1).max(1).values
    boxes = torch.stack([x0 + 1, y0 + 1, x1 - x0 + 1, y1 - y0 + 1], 1).numpy().astype(np.float64)
    return boxes, cols.any(1).numpy()


def measure(boxes: np.ndarray, visible: np.ndarray, occluded: np.ndarray, full_occ: np.ndarray,
            out_of_view: np.ndarray, width: int, height: int,
            extras: dict[str, float]) -> tuple[dict[str, bool], dict[str, float]]:
    """Turn what was generated into the 12 attribute labels (rules in THRESHOLDS) and the measured values."""
    th = THRESHOLDS
    inside = (boxes[:, 0] > 1) & (boxes[:, 1] > 1) & (boxes[:, 0] + boxes[:, 2] <= width) & (
        boxes[:, 1] + boxes[:, 3] <= height)
    valid = ~(full_occ | out_of_view) & visible & inside
    valid[0] = True
    area = boxes[:, 2] * boxes[:, 3]
    aspect = boxes[:, 2] / boxes[:, 3]
    area_ratio = area[valid] / area[0]
    aspect_ratio = aspect[valid] / aspect[0]
    centres = boxes[:, :2] + boxes[:, 2:] / 2
    pair = valid[1:] & valid[:-1]
    motion = P.hypot(*(centres[1:] - centres[:-1]).T) / np.sqrt(area[:-1])
    fm = float(motion[pair].max()) if pair.any() else 0.0
    poc = (occluded >= th["poc_fraction"]) & (occluded < th["foc_fraction"]) & visible
    values = {
        "area_ratio_min": float(area_ratio.min()), "area_ratio_max": float(area_ratio.max()),
        "aspect_ratio_min": float(aspect_ratio.min()), "aspect_ratio_max": float(aspect_ratio.max()),
        "motion_max": fm, "area_min_fraction": float(area[valid].min() / (width * height)),
        "occlusion_max": float(occluded.max()), **extras,
    }
    labels = {
        "IV": extras["gain_ratio"] >= th["iv_gain_ratio"],
        "POC": bool(poc.any()),
        "DEF": extras["deform"] >= th["def_amplitude"],
        "MB": extras["blur_max"] >= _odd(max(3.0, th["mb_width_fraction"] * width)),
        "ROT": extras["rotation_degrees"] >= th["rot_degrees"],
        "BC": bool(extras["clutter"]) or extras["lookalike_near_fraction"] >= th["bc_near_frames"],
        "SV": values["area_ratio_max"] > th["sv_area_ratio"] or values["area_ratio_min"] < 1 / th["sv_area_ratio"],
        "FOC": bool(full_occ.any()),
        "FM": fm > th["fm_fraction"],
        "OV": bool(out_of_view.any()),
        "LR": values["area_min_fraction"] < th["lr_fraction"],
        "ARC": values["aspect_ratio_max"] > th["arc_ratio"] or values["aspect_ratio_min"] < 1 / th["arc_ratio"],
    }
    return {k: bool(labels[k]) for k in ATTRIBUTES}, values


def render_sequence(class_name: str, width: int, height: int, n: int, rng: np.random.Generator,
                    aim: Iterable[str] | None = None, *, depth_rng: np.random.Generator | None = None,
                    camouflage_rng: np.random.Generator | None = None,
                    thermal_rng: np.random.Generator | None = None,
                    low_light_rng: np.random.Generator | None = None) -> RenderedSequence:
    """Plan, render and label one sequence of ``n`` frames of the given class.

    ``aim`` names attributes to stage (e.g. ``{"FOC", "SV"}``; default: drawn at random); labels are measured.
    ``depth_rng`` adds a depth channel, ``thermal_rng`` an infrared one (:mod:`.thermal`), ``camouflage_rng``
    dresses the target in the background and ``low_light_rng`` darkens the colour frames; each draws only from
    its own generator, so ``rng`` (and everything else in the frames) stays as without them.
    """
    with single_thread(), torch.inference_mode():
        return _render(class_name, width, height, n, rng, aim, depth_rng, camouflage_rng, thermal_rng, low_light_rng)


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Run torch single-threaded: the renderer's many small ops lose more to thread sync than they gain."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _render(class_name: str, width: int, height: int, n: int, rng: np.random.Generator,
            aim: Iterable[str] | None, depth_rng: np.random.Generator | None = None,
            camouflage_rng: np.random.Generator | None = None, thermal_rng: np.random.Generator | None = None,
            low_light_rng: np.random.Generator | None = None) -> RenderedSequence:
    glass = class_name in TRANSPARENT_FAMILIES
    if not glass and class_name not in OPAQUE_FAMILIES:
        known = ", ".join(TRANSPARENT_CLASSES + OPAQUE_CLASSES)
        raise FusionAdapterError(f"unknown synthetic class {class_name!r}; known classes: {known}")
    family = TRANSPARENT_FAMILIES[class_name] if glass else OPAQUE_FAMILIES[class_name]
    draws = {k: bool(rng.random() < p) for k, p in PLAN_PROBABILITY.items()}
    if aim is None:
        plan = draws
    else:
        aim = set(aim)
        if aim - set(ATTRIBUTES):
            raise FusionAdapterError(
                f"unknown attributes {sorted(aim - set(ATTRIBUTES))}; known: {', '.join(ATTRIBUTES)}"
            )
        plan = {k: k in aim for k in ATTRIBUTES}
    if plan["FOC"]:
        plan["POC"] = False

    target, target_info = plan_target(rng, family, n, width, height, plan)
    target.glass = glass
    if not glass:
        target.texture = object_texture(rng)[None]
    occluder = None
    if plan["FOC"] or plan["POC"]:
        avoid = target_info["ov_first_half"] if plan["OV"] else None
        occluder = plan_occluder(rng, target, n, width, height, plan["FOC"], avoid)
    distractors, distractor_info = plan_distractors(rng, target, class_name, n, width, height, plan["BC"], glass)
    gain, cast, drift = plan_lighting(rng, n, plan["IV"])
    blur_len, blur_direction = plan_blur(rng, n, width, plan["MB"], target_info["windows"].get("FM"), target)

    cw, ch = int(width * 1.35), int(height * 1.35)
    canvas, scene_kind = make_scene(rng, ch, cw, plan["BC"])
    view = camera(rng, n, width, height, cw, ch)
    image = P.sample_axes(canvas, *camera_axes(view, width, height))
    camouflage = None
    if camouflage_rng is not None:
        camouflage = camouflage_target(camouflage_rng, target, canvas, view)
    layers: list[DepthLayer] | None = [] if depth_rng is not None or thermal_rng is not None else None

    def draw(actor: Actor, role: str) -> tuple[Tensor, Tensor]:
        nonlocal image
        fields: dict[str, Tensor] | None = {} if layers is not None else None
        image, sil, glass_alpha = render_actor(image, actor, fields)
        if layers is not None and fields is not None:
            layers.append(DepthLayer(role, sil, glass_alpha, fields["height"], np.sqrt(actor.sx * actor.sy)))
        return sil, glass_alpha

    for actor in distractors:
        draw(actor, "distractor")
    silhouette, body = draw(target, "target")
    cover = draw(occluder, "occluder")[0] if occluder is not None else torch.zeros_like(silhouette)

    light = torch.from_numpy(gain.astype(np.float32)).view(-1, 1, 1, 1) * (
        1 + torch.from_numpy(cast.astype(np.float32)).view(-1, 3, 1, 1))
    dirx = torch.from_numpy(P.cos(drift).astype(np.float32)).view(-1, 1, 1, 1)
    diry = torch.from_numpy(P.sin(drift).astype(np.float32)).view(-1, 1, 1, 1)
    xs = torch.arange(width, dtype=torch.float32).view(1, 1, 1, width) / width - 0.5
    ys = torch.arange(height, dtype=torch.float32).view(1, 1, height, 1) / height - 0.5
    falloff = 1 + 0.18 * (xs * dirx + ys * diry)
    image = image * light * falloff
    for i in np.nonzero(blur_len > 1)[0]:
        image[i:i + 1] = P.motion_blur(image[i:i + 1], int(blur_len[i]), *blur_direction[i])
    night = None
    if low_light_rng is not None:
        image, night = low_light(low_light_rng, image)
    frames = (image.clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(0, 2, 3, 1).contiguous().numpy()

    sil = silhouette[:, 0] > 0.5
    vis_area = sil.sum((1, 2)).numpy().astype(np.float64)
    hidden = (sil & (cover[:, 0] > 0.5)).sum((1, 2)).numpy()
    occluded = np.where(vis_area > 0, hidden / np.maximum(vis_area, 1), 0.0)
    fill = vis_area[0] / (4 * target.sx[0] * target.sy[0])
    expected = fill * 4 * target.sx * target.sy
    out_of_view = vis_area < THRESHOLDS["ov_fraction"] * expected
    full_occ = (occluded >= THRESHOLDS["foc_fraction"]) & ~out_of_view
    boxes, visible = _boxes(sil)
    for i in range(1, n):
        if out_of_view[i] or not visible[i]:
            boxes[i] = boxes[i - 1]
    masks = ((body[:, 0] > 0.5) & (cover[:, 0] <= 0.5)).to(torch.uint8).numpy() * 255
    target_masks = ((silhouette[:, 0] > 0.5) & (cover[:, 0] <= 0.5)).to(torch.uint8).numpy() * 255

    near = np.zeros(n, dtype=bool)
    size = np.sqrt(target.sx * target.sy) * 2
    for actor, d in zip(distractors, distractor_info):
        if d["lookalike"]:
            near |= P.hypot(actor.cx - target.cx, actor.cy - target.cy) < THRESHOLDS["bc_near_sizes"] * size
    extras = {
        "gain_ratio": float(gain.max() / gain.min()),
        "deform": float(target.deform),
        "blur_max": float(blur_len.max()),
        "rotation_degrees": 0.0 if family.symmetric else float(np.degrees(np.ptp(target.angle))),
        "clutter": float(plan["BC"]),
        "lookalike_near_fraction": float(near.mean()),
    }
    attributes, values = measure(boxes, visible, occluded, full_occ, out_of_view, width, height, extras)
    info = {"scene": scene_kind, "planned": [k for k in ATTRIBUTES if plan[k]], "distractors": distractor_info,
            "occluder": None if occluder is None else ("full" if plan["FOC"] else "partial"), "measured": values}
    depth = infrared = None
    if layers is not None and depth_rng is not None:
        depth, info["depth"] = render_depth(depth_rng, layers, n, height, width)
    if layers is not None and thermal_rng is not None:
        infrared, info["thermal"] = render_thermal(thermal_rng, layers, n, height, width)
    if camouflage is not None:
        info["camouflage_params"] = camouflage
    if night is not None:
        info["low_light"] = night
    return RenderedSequence(frames, masks.astype(np.uint8), boxes, full_occ, out_of_view, attributes, info,
                            target_masks.astype(np.uint8), depth, infrared)
