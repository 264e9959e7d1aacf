"""Object shape families: signed distance fields and surface fields in object-local coordinates.

Every function takes local coordinates ``u`` (right) and ``v`` (down), tensors of shape (T, 1, H, W)
where the object roughly fills [-1, 1] x [-1, 1], plus per-frame deformation tensors, and returns a
:class:`Shape`. The renderer turns that into pixels (refraction for glass, texture for opaque bodies).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from . import portable as P

Tensor = torch.Tensor


@dataclass
class Shape:
    """Fields of one object over all frames; every tensor broadcasts to (T, C, H, W)."""

    sdf: Tensor
    height: Tensor
    lens: tuple[Tensor, Tensor] | None = None
    tint: Tensor | None = None
    highlight: Tensor | None = None
    marks: Tensor | None = None
    opaque_alpha: Tensor | None = None
    opaque_rgb: Tensor | None = None


@dataclass(frozen=True)
class ShapeFamily:
    """A class's look: its shape function and the optical constants of its glass."""

    fn: Callable[..., Shape]
    aspect: float
    refraction: float = 0.5
    tint: tuple[float, float, float] = (0.97, 0.99, 1.0)
    absorb: float = 0.1
    symmetric: bool = False
    deformable: bool = False
    rim: float = 0.7


def sd_circle(u: Tensor, v: Tensor, cu: float, cv: float, r: float) -> Tensor:
    """Signed distance to a circle (negative inside)."""
    return P.hypot(u - cu, v - cv) - r


def sd_ellipse(u: Tensor, v: Tensor, cu: float, cv: float, a: float, b: float) -> Tensor:
    """Approximate signed distance to an axis-aligned ellipse."""
    return (P.hypot((u - cu) / a, (v - cv) / b) - 1.0) * min(a, b)


def sd_box(u: Tensor, v: Tensor, cu: float, cv: float, hu: float, hv: float, r: float = 0.0) -> Tensor:
    """Signed distance to an axis-aligned rounded box with half sizes (hu, hv) and corner radius r."""
    qx = (u - cu).abs() - hu + r
    qy = (v - cv).abs() - hv + r
    outside = P.hypot(qx.clamp(min=0), qy.clamp(min=0))
    inside = torch.maximum(qx, qy).clamp(max=0)
    return outside + inside - r


def sd_taper(u: Tensor, v: Tensor, v0: float, v1: float, w0: float, w1: float, r: float = 0.0) -> Tensor:
    """Approximate signed distance to a vertical trapezoid: half width w0 at v0 (top), w1 at v1 (bottom)."""
    t = ((v - v0) / (v1 - v0)).clamp(0, 1)
    half = w0 + (w1 - w0) * t
    qx = u.abs() - half + r
    qy = (v - 0.5 * (v0 + v1)).abs() - 0.5 * (v1 - v0) + r
    outside = P.hypot(qx.clamp(min=0), qy.clamp(min=0))
    inside = torch.maximum(qx, qy).clamp(max=0)
    return outside + inside - r


def smin(a: Tensor, b: Tensor, k: float) -> Tensor:
    """Smooth union of two distance fields (polynomial smooth minimum, blend width k)."""
    h = (0.5 + 0.5 * (b - a) / k).clamp(0, 1)
    return b + (a - b) * h - k * h * (1 - h)


def dome(sdf: Tensor, depth: float) -> Tensor:
    """A rounded thickness profile from a distance field: 0 at the outline, 1 deeper than ``depth``."""
    d = (-sdf / depth).clamp(0, 1)
    return torch.sqrt((1 - (1 - d) ** 2).clamp(min=0))


def cylinder(u: Tensor, half_width: Tensor | float, sdf: Tensor) -> Tensor:
    """Thickness of a vertical cylinder of the given half width, zero outside ``sdf``."""
    x = (u / half_width).clamp(-1, 1)
    return torch.sqrt((1 - x * x).clamp(min=0)) * (sdf < 0)


def spot(u: Tensor, v: Tensor, cu: float, cv: float, su: float, sv: float) -> Tensor:
    """A soft elliptical highlight."""
    return P.exp(-(((u - cu) / su) ** 2) - ((v - cv) / sv) ** 2)


def _lines(v: Tensor, u: Tensor, levels: tuple[float, ...], u0: float, u1: float, width: float) -> Tensor:
    out = torch.zeros_like(v)
    for level in levels:
        out = torch.maximum(out, P.exp(-(((v - level) / width) ** 2)))
    return out * ((u > u0) & (u < u1))


def _metal(u: Tensor, v: Tensor, base: tuple[float, float, float], ridges: float = 0.0) -> Tensor:
    shade = 0.65 + 0.35 * P.cos(u * 2.2)
    if ridges:
        shade = shade * (0.8 + 0.2 * P.sin(v * ridges))
    color = torch.tensor(base, dtype=u.dtype).view(1, 3, 1, 1)
    return (color * shade).clamp(0, 1)


def beaker(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """Beaker: a straight cylinder with a spout at the top left, graduation marks and maybe water."""
    body = sd_box(u, v, 0.0, 0.05, 0.82, 0.92, 0.06)
    spout = sd_ellipse(u, v, -0.82, -0.86, 0.16, 0.07)
    sdf = smin(body, spout, 0.05)
    height = cylinder(u, 0.84, sdf)
    level = float(ctx["liquid"])
    liquid = (v > level).float() * (sdf < -0.02)
    lens_u = -0.15 * u - 0.9 * u * liquid
    tint = 1 - liquid * torch.tensor([0.12, 0.04, 0.0]).view(1, 3, 1, 1)
    highlight = spot(u, v, -0.5, -0.1, 0.09, 0.7) + 0.6 * spot(u, v, 0.55, 0.0, 0.05, 0.6)
    marks = _lines(v, u, (-0.55, -0.3, -0.05, 0.2, 0.45, 0.7), 0.15, 0.5, 0.025) + 0.8 * P.exp(
        -(((v + 0.9) / 0.035) ** 2)
    ) * (body < 0)
    return Shape(sdf, height, (lens_u, 0.0 * v), tint, highlight, marks.clamp(0, 1))


def bubble_balloon(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """BubbleBalloon: a clear plastic balloon, pear shaped, with a knot and confetti inside."""
    squash = ctx["deform"] * P.sin(ctx["phase"])
    uu, vv = u * (1 + squash), v * (1 - squash)
    narrowing = 1 - 0.18 * (vv.clamp(min=0))
    sdf = (P.hypot(uu / (0.86 * narrowing), (vv + 0.05) / 0.86) - 1) * 0.86
    knot = sd_taper(u, v, 0.8, 0.98, 0.03, 0.1, 0.01)
    height = dome(sdf, 0.35)
    confetti = torch.zeros_like(u)
    palette = ((0.95, 0.3, 0.5), (0.3, 0.7, 0.95), (0.98, 0.85, 0.2), (0.5, 0.9, 0.4))
    weights = []
    for i in range(9):
        a, r = 2.1 * i + 0.7, 0.25 + 0.06 * (i % 5)
        dot = (sd_circle(u, v, r * P.cos(a), 0.2 + r * P.sin(a) * 0.9, 0.07) < 0).float()
        confetti = torch.maximum(confetti, dot)
        weights.append(dot)
    colors = sum(w * torch.tensor(palette[i % 4]).view(1, 3, 1, 1) for i, w in enumerate(weights))
    opaque_alpha = torch.maximum(confetti * 0.9, (knot < 0).float())
    opaque_rgb = torch.where(knot < 0, torch.tensor([0.85, 0.85, 0.9]).view(1, 3, 1, 1), colors.clamp(0, 1))
    highlight = spot(u, v, -0.4, -0.45, 0.16, 0.12) + 0.5 * spot(u, v, 0.45, 0.35, 0.06, 0.12)
    return Shape(torch.minimum(sdf, knot), height, (-0.1 * u, -0.1 * v), None, highlight, None, opaque_alpha,
                 opaque_rgb)


def bulb(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """Bulb: a glass globe narrowing to a neck, a screw base of metal and a filament inside."""
    globe = sd_circle(u, v, 0.0, -0.3, 0.7)
    neck = sd_taper(u, v, -0.1, 0.5, 0.42, 0.3, 0.02)
    glass = smin(globe, neck, 0.15)
    base = sd_box(u, v, 0.0, 0.72, 0.3, 0.24, 0.06)
    sdf = torch.minimum(glass, base)
    height = dome(glass, 0.45)
    r = P.hypot(u, v + 0.3) / 0.7
    lens = (-0.45 * u * (r < 1), -0.45 * (v + 0.3) * (r < 1))
    filament = P.exp(-((((v + 0.25) - 0.12 * P.cos(u * 14)) / 0.025) ** 2)) * (u.abs() < 0.22)
    filament = filament + P.exp(-(((u.abs() - 0.2) / 0.02) ** 2)) * ((v > -0.25) & (v < 0.45))
    opaque_alpha = torch.maximum((base < 0).float(), 0.85 * filament.clamp(0, 1) * (glass < 0))
    metal = _metal(u, v, (0.78, 0.74, 0.62), ridges=40.0)
    wire = torch.tensor([0.25, 0.2, 0.15]).view(1, 3, 1, 1).expand_as(metal)
    opaque_rgb = torch.where(base < 0, metal, wire)
    highlight = spot(u, v, -0.32, -0.6, 0.14, 0.1) + 0.4 * spot(u, v, 0.3, -0.1, 0.05, 0.18)
    return Shape(sdf, height, lens, None, highlight, None, opaque_alpha, opaque_rgb)


def flask(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """Flask: an Erlenmeyer cone with a narrow neck and a lip, often holding coloured liquid."""
    cone = sd_taper(u, v, -0.35, 0.92, 0.2, 0.92, 0.08)
    neck = sd_box(u, v, 0.0, -0.65, 0.2, 0.33, 0.02)
    lip = sd_box(u, v, 0.0, -0.95, 0.26, 0.05, 0.02)
    sdf = torch.minimum(smin(cone, neck, 0.08), lip)
    height = dome(sdf, 0.3)
    level = float(ctx["liquid"])
    liquid = (v > level).float() * (sdf < -0.03)
    tint = 1 - liquid * torch.tensor([0.0, 0.35, 0.45]).view(1, 3, 1, 1)
    lens = (-0.2 * u - 0.7 * u * liquid, -0.3 * (v - 0.6) * liquid)
    highlight = spot(u, v, -0.35, 0.35, 0.07, 0.35) + spot(u, v, -0.08, -0.7, 0.04, 0.2)
    return Shape(sdf, height, lens, tint, highlight)


def glass_ball(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """GlassBall: a solid sphere that shows the scene behind it upside down and shrunk."""
    r = P.hypot(u, v)
    sdf = r - 1.0
    height = torch.sqrt((1 - r * r).clamp(min=0))
    inside = (r < 1).float()
    lens = (-1.6 * u * inside, -1.6 * v * inside)
    highlight = spot(u, v, -0.38, -0.42, 0.14, 0.11) + 0.35 * spot(u, v, 0.35, 0.55, 0.22, 0.1)
    return Shape(sdf, height, lens, None, highlight)


def glass_bottle(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """GlassBottle: body, rounded shoulder and neck of tinted glass."""
    body = sd_box(u, v, 0.0, 0.35, 0.8, 0.63, 0.12)
    shoulder = sd_ellipse(u, v, 0.0, -0.2, 0.8, 0.35)
    neck = sd_box(u, v, 0.0, -0.68, 0.28, 0.3, 0.04)
    lip = sd_box(u, v, 0.0, -0.97, 0.33, 0.04, 0.02)
    sdf = torch.minimum(smin(smin(body, shoulder, 0.1), neck, 0.2), lip)
    height = cylinder(u, 0.82, sdf)
    highlight = spot(u, v, -0.5, 0.25, 0.08, 0.55) + 0.7 * spot(u, v, -0.12, -0.7, 0.05, 0.2)
    return Shape(sdf, height, (-0.35 * u, 0.0 * v), None, highlight)


def glass_cup(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """GlassCup: a tumbler, wider at the top, with a thick base."""
    sdf = sd_taper(u, v, -0.95, 0.95, 0.95, 0.72, 0.05)
    base = ((v - 0.7) / 0.25).clamp(0, 1)
    height = cylinder(u, 0.95, sdf) * (1 - base) + base * dome(sdf, 0.15)
    lens = (-0.2 * u - 0.5 * u * base, -0.4 * (v - 0.8) * base)
    highlight = spot(u, v, -0.55, -0.15, 0.07, 0.6) + 0.5 * spot(u, v, 0.5, 0.8, 0.2, 0.05)
    rim = P.exp(-(((v + 0.93) / 0.04) ** 2)) * (sdf < 0)
    return Shape(sdf, height, lens, None, highlight, rim)


def glass_jar(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """GlassJar: a wide jar with a metal screw lid."""
    body = sd_box(u, v, 0.0, 0.12, 0.95, 0.86, 0.18)
    lid = sd_box(u, v, 0.0, -0.86, 0.84, 0.14, 0.04)
    sdf = torch.minimum(body, lid)
    height = cylinder(u, 0.95, body)
    opaque_alpha = (lid < 0).float()
    opaque_rgb = _metal(u, v, (0.72, 0.7, 0.7), ridges=60.0)
    highlight = spot(u, v, -0.6, 0.1, 0.08, 0.6) + 0.5 * spot(u, v, 0.62, 0.2, 0.05, 0.5)
    return Shape(sdf, height, (-0.25 * u, 0.0 * v), None, highlight, None, opaque_alpha, opaque_rgb)


def glass_slab(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """GlassSlab: a thick flat pane with bevelled edges that shifts the scene behind it."""
    sdf = sd_box(u, v, 0.0, 0.0, 1.0, 1.0, 0.05)
    height = dome(sdf, 0.12)
    inside = (sdf < 0).float()
    lens = (0.08 * inside + 0.0 * u, 0.05 * inside)
    edge = (1 - height) * inside
    tint = 1 - edge * torch.tensor([0.25, 0.05, 0.18]).view(1, 3, 1, 1)
    highlight = P.exp(-(((u + v + 0.7) / 0.12) ** 2)) * 0.6 + 0.5 * P.exp(-(((u + v - 0.4) / 0.05) ** 2))
    return Shape(sdf, height, lens, tint, highlight * inside)


def juggle_bubble(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """JuggleBubble: a thin soap-like film sphere with a rainbow sheen and little refraction."""
    theta = P.atan2(v, u)
    wobble = ctx["deform"] * P.sin(2 * theta + ctx["phase"])
    r = P.hypot(u, v) / (0.92 * (1 + wobble))
    sdf = (r - 1.0) * 0.92
    height = torch.sqrt((1 - r * r).clamp(min=0))
    film = (1 - height) * (r < 1)
    hue = 6 * film + theta
    rainbow = torch.cat([P.cos(hue), P.cos(hue - 2.1), P.cos(hue + 2.1)], dim=1)
    tint = 1 + 0.35 * film * rainbow
    highlight = spot(u, v, -0.4, -0.45, 0.2, 0.12) + 0.4 * spot(u, v, 0.45, 0.4, 0.1, 0.1)
    return Shape(sdf, height, (0.05 * u, 0.05 * v), tint, highlight)


def magnifying_glass(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """MagnifyingGlass: a round lens that magnifies, in a dark frame with a handle."""
    lens_sdf = sd_circle(u, v, 0.0, -0.38, 0.58)
    ring = lens_sdf.abs() - 0.06
    handle = sd_box(u, v, 0.0, 0.6, 0.11, 0.4, 0.08)
    sdf = torch.minimum(torch.minimum(lens_sdf, ring), handle)
    r = P.hypot(u, v + 0.38) / 0.58
    inside = (r < 1).float()
    height = torch.sqrt((1 - r * r).clamp(min=0)) * inside
    lens = (-0.5 * u * inside, -0.5 * (v + 0.38) * inside)
    opaque_alpha = torch.maximum((ring < 0).float(), (handle < 0).float())
    color = ctx["accent"].view(1, 3, 1, 1)
    opaque_rgb = (color * (0.6 + 0.4 * P.cos(u * 5))).clamp(0, 1)
    highlight = spot(u, v, -0.22, -0.62, 0.12, 0.08)
    return Shape(sdf, height, lens, None, highlight, None, opaque_alpha, opaque_rgb)


def shot_glass(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """ShotGlass: a small tapered glass with a very thick, heavy base."""
    sdf = sd_taper(u, v, -0.95, 0.95, 0.95, 0.7, 0.06)
    base = ((v - 0.25) / 0.3).clamp(0, 1)
    height = cylinder(u, 0.95, sdf) * (1 - base) + base
    lens = (-0.25 * u - 0.9 * u * base, -0.6 * (v - 0.6) * base)
    highlight = spot(u, v, -0.55, -0.3, 0.08, 0.45) + 0.6 * spot(u, v, 0.1, 0.55, 0.4, 0.05)
    rim = P.exp(-(((v + 0.92) / 0.05) ** 2)) * (sdf < 0)
    return Shape(sdf, height, lens, None, highlight, rim)


def transparent_animal(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """TransparentAnimal: a glass bird figurine (body, head, beak, tail) with a tint."""
    wag = 0.08 * P.sin(ctx["phase"])
    body = sd_ellipse(u, v, -0.05, 0.25, 0.68, 0.5)
    head = sd_circle(u, v, 0.52, -0.42, 0.3)
    tail = sd_taper(v - 0.1 - wag * (u + 0.5), -u, 0.45, 1.0, 0.1, 0.32, 0.03)
    sdf = smin(smin(body, head, 0.2), tail, 0.15)
    sdf = torch.minimum(sdf, sd_ellipse(u, v, 0.93, -0.42, 0.1, 0.05))
    height = dome(sdf, 0.3)
    eye = (sd_circle(u, v, 0.6, -0.5, 0.05) < 0).float()
    highlight = spot(u, v, 0.4, -0.58, 0.1, 0.06) + spot(u, v, -0.3, 0.0, 0.25, 0.08)
    return Shape(sdf, height, (-0.3 * u, -0.3 * v), None, highlight, None, eye, torch.zeros(1, 3, 1, 1))


def wine_glass(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """WineGlass: a bowl on a thin stem and a flat foot, sometimes with red wine."""
    bowl = sd_ellipse(u, v, 0.0, -0.45, 0.85, 0.55)
    bowl = torch.maximum(bowl, -(v + 1.0) * 0.5)
    stem = sd_box(u, v, 0.0, 0.4, 0.06, 0.45, 0.02)
    foot = sd_ellipse(u, v, 0.0, 0.93, 0.7, 0.07)
    sdf = smin(smin(bowl, stem, 0.12), foot, 0.05)
    height = dome(sdf, 0.25)
    level = float(ctx["liquid"]) * 0.5 - 0.45
    wine = (v > level).float() * (bowl < -0.03)
    tint = 1 - wine * torch.tensor([0.2, 0.75, 0.7]).view(1, 3, 1, 1)
    lens = (-0.3 * u - 0.6 * u * wine, -0.2 * (v + 0.45) - 0.4 * (v + 0.45) * wine)
    highlight = spot(u, v, -0.5, -0.6, 0.1, 0.22) + 0.6 * spot(u, v, -0.02, 0.4, 0.03, 0.35)
    return Shape(sdf, height, lens, tint, highlight)


def wubble_bubble(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """WubbleBubble: a big tinted rubbery bubble whose outline wobbles all the time."""
    theta = P.atan2(v, u)
    phase = ctx["phase"]
    a = ctx["deform"]
    wobble = a * (P.sin(2 * theta + phase) + 0.6 * P.sin(3 * theta - 1.3 * phase + 1.0)
                  + 0.4 * P.sin(5 * theta + 0.7 * phase + 2.0))
    radius = 0.85 * (1 + 0.5 * wobble)
    r = P.hypot(u, v) / radius
    sdf = (r - 1.0) * 0.85
    height = torch.sqrt((1 - r * r).clamp(min=0))
    inside = (r < 1).float()
    nozzle = sd_box(u, v, 0.0, 0.93, 0.07, 0.07, 0.03)
    opaque_alpha = (nozzle < 0).float()
    highlight = spot(u, v, -0.35, -0.4, 0.2, 0.14) + 0.3 * spot(u, v, 0.4, 0.3, 0.1, 0.2)
    return Shape(torch.minimum(sdf, nozzle), height, (-0.35 * u * inside, -0.35 * v * inside), None, highlight,
                 None, opaque_alpha, ctx["accent"].view(1, 3, 1, 1) * 0.8)


def box(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """A rounded box (opaque set: cartons, books, phones)."""
    sdf = sd_box(u, v, 0.0, 0.0, 1.0, 1.0, 0.12)
    return Shape(sdf, dome(sdf, 0.25))


def mug(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """A mug: a cylinder with a ring handle on the right (opaque set)."""
    body = sd_box(u, v, -0.15, 0.0, 0.72, 1.0, 0.08)
    handle = (sd_ellipse(u, v, 0.62, 0.0, 0.3, 0.4).abs() - 0.08)
    sdf = torch.minimum(body, handle)
    return Shape(sdf, torch.maximum(cylinder(u + 0.15, 0.72, body), dome(handle, 0.08)))


def can(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """A drink can: a cylinder with rims (opaque set)."""
    sdf = sd_box(u, v, 0.0, 0.0, 0.9, 1.0, 0.1)
    return Shape(sdf, cylinder(u, 0.9, sdf))


TRANSPARENT_FAMILIES: dict[str, ShapeFamily] = {
    "Beaker": ShapeFamily(beaker, aspect=0.8, refraction=0.5),
    "BubbleBalloon": ShapeFamily(bubble_balloon, aspect=0.9, refraction=0.25, deformable=True,
                                 tint=(0.98, 0.98, 1.0)),
    "Bulb": ShapeFamily(bulb, aspect=0.7, refraction=0.5, tint=(1.0, 0.99, 0.95)),
    "Flask": ShapeFamily(flask, aspect=0.85, refraction=0.6),
    "GlassBall": ShapeFamily(glass_ball, aspect=1.0, refraction=0.8, symmetric=True, absorb=0.15),
    "GlassBottle": ShapeFamily(glass_bottle, aspect=0.42, refraction=0.6, tint=(0.8, 0.95, 0.78), absorb=0.3),
    "GlassCup": ShapeFamily(glass_cup, aspect=0.8, refraction=0.5),
    "GlassJar": ShapeFamily(glass_jar, aspect=0.9, refraction=0.45),
    "GlassSlab": ShapeFamily(glass_slab, aspect=1.35, refraction=0.9, tint=(0.92, 0.98, 0.95), absorb=0.05),
    "JuggleBubble": ShapeFamily(juggle_bubble, aspect=1.0, refraction=0.1, symmetric=True, deformable=True,
                                tint=(1.0, 1.0, 1.0), absorb=0.0, rim=0.9),
    "MagnifyingGlass": ShapeFamily(magnifying_glass, aspect=0.6, refraction=0.4),
    "ShotGlass": ShapeFamily(shot_glass, aspect=0.9, refraction=0.5),
    "TransparentAnimal": ShapeFamily(transparent_animal, aspect=1.2, refraction=0.45, tint=(0.9, 0.96, 1.0),
                                     absorb=0.08),
    "WineGlass": ShapeFamily(wine_glass, aspect=0.58, refraction=0.5),
    "WubbleBubble": ShapeFamily(wubble_bubble, aspect=1.0, refraction=0.4, symmetric=True, deformable=True,
                                absorb=0.2),
}

OPAQUE_FAMILIES: dict[str, ShapeFamily] = {
    "OpaqueBall": ShapeFamily(glass_ball, aspect=1.0, symmetric=False),
    "OpaqueBottle": ShapeFamily(glass_bottle, aspect=0.42),
    "OpaqueBox": ShapeFamily(box, aspect=0.75),
    "OpaqueCan": ShapeFamily(can, aspect=0.6),
    "OpaqueMug": ShapeFamily(mug, aspect=1.0),
    "OpaqueToy": ShapeFamily(transparent_animal, aspect=1.2),
}


def pole(u: Tensor, v: Tensor, ctx: dict[str, Tensor]) -> Shape:
    """An occluder: a long post, board or trunk crossing the frame."""
    sdf = sd_box(u, v, 0.0, 0.0, 1.0, 1.0, 0.05)
    return Shape(sdf, cylinder(u, 1.0, sdf))
