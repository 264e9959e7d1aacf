"""Procedural scenes and surface textures, made from noise, stripes, tiles and shapes (no image files).

Everything is drawn with whole-image tensor operations built from ``portable``'s primitives, and randomness comes
from a numpy Generator, so a seed gives the same picture, bit for bit, on every CPU.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from . import portable as P

Tensor = torch.Tensor


def hsv(h: float, s: float, v: float) -> Tensor:
    """One RGB colour (3,) from hue in turns, saturation and value in [0, 1]."""
    i = int(h * 6) % 6
    f = h * 6 - math.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return torch.tensor(rgb, dtype=torch.float32)


def noise(rng: np.random.Generator, h: int, w: int, cells: float, channels: int = 1) -> Tensor:
    """Smooth value noise in [0, 1] of shape (channels, h, w) with about ``cells`` bumps across the width."""
    gw = max(2, int(round(cells)))
    gh = max(2, int(round(cells * h / w)))
    grid = torch.from_numpy(rng.random((1, channels, gh + 2, gw + 2), dtype=np.float32))
    up = P.resize(grid, (h + 2 * h // gh, w + 2 * w // gw), "bicubic")
    oy, ox = h // gh, w // gw
    return up[0, :, oy:oy + h, ox:ox + w].clamp(0, 1)


def fbm(rng: np.random.Generator, h: int, w: int, cells: float, octaves: int = 4, channels: int = 1) -> Tensor:
    """Multi-octave noise (fractal sum, each octave twice as fine and half as strong), in [0, 1]."""
    total = torch.zeros(channels, h, w)
    weight = 0.0
    for o in range(octaves):
        amp = 0.5**o
        total += amp * noise(rng, h, w, cells * 2**o, channels)
        weight += amp
    out = total / weight
    lo, hi = out.amin(dim=(1, 2), keepdim=True), out.amax(dim=(1, 2), keepdim=True)
    return (out - lo) / (hi - lo + 1e-6)


def _grid(h: int, w: int) -> tuple[Tensor, Tensor]:
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    return xs, ys


def _palette(rng: np.random.Generator, n: int, saturation: tuple[float, float], value: tuple[float, float]) -> Tensor:
    base = rng.random()
    hues = P.mod(base + rng.normal(0, 0.12, n) + rng.integers(0, 3, n) / 3.0 * (rng.random(n) < 0.3), 1.0)
    return torch.stack([hsv(float(hh), float(rng.uniform(*saturation)), float(rng.uniform(*value))) for hh in hues])


def _mix(a: Tensor, b: Tensor, t: Tensor) -> Tensor:
    return a * (1 - t) + b * t


def wood(rng: np.random.Generator, h: int, w: int) -> Tensor:
    """Wood grain: noise-warped stripes in browns."""
    xs, ys = _grid(h, w)
    warp = fbm(rng, h, w, 3, 3)[0] * 12
    period = rng.uniform(5, 11)
    rings = 0.5 + 0.5 * P.sin((ys + warp + 0.15 * xs * rng.uniform(-1, 1)) * 2 * math.pi / period)
    fine = fbm(rng, h, w, 40, 2)[0]
    dark, light = hsv(rng.uniform(0.05, 0.1), rng.uniform(0.5, 0.75), rng.uniform(0.25, 0.4)), hsv(
        rng.uniform(0.06, 0.11), rng.uniform(0.4, 0.6), rng.uniform(0.55, 0.8))
    t = (rings**2 * 0.7 + fine * 0.3)[None]
    return _mix(dark[:, None, None], light[:, None, None], t)


def floor_tiles(rng: np.random.Generator, h: int, w: int, horizon: float) -> Tensor:
    """A tiled floor seen in perspective below a horizon row (checker or plain tiles with grout)."""
    xs, ys = _grid(h, w)
    depth = 40.0 / (ys - horizon + 4).clamp(min=1)
    fx = (xs - w * rng.uniform(0.3, 0.7)) * depth / 12
    fz = depth * rng.uniform(6, 12)
    tx, tz = torch.floor(fx), torch.floor(fz)
    grout = ((fx - tx).clamp(0, 1) < 0.06) | ((fz - tz) < 0.06)
    a, b = _palette(rng, 2, (0.05, 0.4), (0.45, 0.9))
    checker = P.mod(tx + tz, 2)[None] * float(rng.random() < 0.6)
    base = _mix(a[:, None, None], b[:, None, None], checker)
    base = base * (0.85 + 0.15 * fbm(rng, h, w, 20, 2))
    return torch.where(grout[None], base * 0.55, base)


def bricks(rng: np.random.Generator, h: int, w: int) -> Tensor:
    """A brick or tile wall: offset rows, per-brick colour jitter and mortar lines."""
    xs, ys = _grid(h, w)
    bh = rng.uniform(8, 16)
    bw = bh * rng.uniform(1.8, 3.2)
    row = torch.floor(ys / bh)
    xo = xs + P.mod(row, 2) * bw * 0.5
    col = torch.floor(xo / bw)
    table = torch.from_numpy(rng.random((64, 64), dtype=np.float32))
    jitter = table[row.long() % 64, col.long() % 64]
    mortar = ((xo / bw - col) < 0.06) | ((ys / bh - row) < 0.1)
    base = hsv(rng.uniform(0.0, 0.1) if rng.random() < 0.7 else rng.random(), rng.uniform(0.2, 0.6),
               rng.uniform(0.45, 0.75))
    color = base[:, None, None] * (0.75 + 0.45 * jitter[None]) * (0.85 + 0.3 * fbm(rng, h, w, 30, 2))
    return torch.where(mortar[None], torch.full_like(color, float(rng.uniform(0.6, 0.85))), color).clamp(0, 1)


def wall(rng: np.random.Generator, h: int, w: int) -> Tensor:
    """A painted wall: a soft gradient, faint blotches, sometimes wallpaper stripes."""
    a, b = _palette(rng, 2, (0.05, 0.45), (0.55, 0.95))
    xs, ys = _grid(h, w)
    t = (ys / h * rng.uniform(0.5, 1.0) + xs / w * rng.uniform(-0.3, 0.3))[None].clamp(0, 1)
    color = _mix(a[:, None, None], b[:, None, None], t) * (0.9 + 0.1 * fbm(rng, h, w, 4, 3))
    if rng.random() < 0.4:
        period = rng.uniform(6, 18)
        stripes = 0.5 + 0.5 * P.sin(xs * 2 * math.pi / period)
        color = color * (0.85 + 0.15 * stripes[None])
    return color


def sky(rng: np.random.Generator, h: int, w: int) -> Tensor:
    """A sky gradient with noise clouds."""
    xs, ys = _grid(h, w)
    top, bottom = hsv(rng.uniform(0.55, 0.64), rng.uniform(0.35, 0.7), rng.uniform(0.7, 0.95)), hsv(
        rng.uniform(0.5, 0.6), rng.uniform(0.05, 0.25), rng.uniform(0.85, 1.0))
    color = _mix(top[:, None, None], bottom[:, None, None], (ys / h)[None])
    clouds = ((fbm(rng, h, w, 3, 5) - 0.45) * 3).clamp(0, 1)
    return _mix(color, torch.ones_like(color) * 0.97, clouds * 0.8)


def foliage(rng: np.random.Generator, h: int, w: int) -> Tensor:
    """Trees and bushes: layered green noise with dark gaps."""
    leaves = fbm(rng, h, w, 10, 5, channels=1)
    hue = rng.uniform(0.18, 0.33)
    dark, light = hsv(hue, 0.7, 0.18), hsv(hue + rng.uniform(-0.05, 0.05), 0.6, rng.uniform(0.55, 0.8))
    return _mix(dark[:, None, None], light[:, None, None], leaves * torch.sqrt(leaves))


def shelf(rng: np.random.Generator, h: int, w: int) -> Tensor:
    """A bookshelf: rows of boards, each holding books of random widths, heights and colours."""
    xs, ys = _grid(h, w)
    board_h = rng.uniform(0.16, 0.28) * h
    row = torch.floor(ys / board_h)
    in_row = ys / board_h - row
    widths = (rng.uniform(0.01, 0.035, size=(32, 64)) * w).astype(np.float32)
    edges = torch.from_numpy(np.cumsum(widths, axis=1))
    row_edges = edges[row[:, 0].long() % 32].contiguous()
    book = torch.searchsorted(row_edges, xs.contiguous()).clamp(max=63)
    right = torch.gather(row_edges, 1, book)
    left = torch.gather(row_edges, 1, (book - 1).clamp(min=0)) * (book > 0)
    spine = 0.7 + 0.3 * P.sin(math.pi * ((xs - left) / (right - left)).clamp(0, 1))
    colors = _palette(rng, 64, (0.3, 0.9), (0.25, 0.85))
    heights = torch.from_numpy(rng.uniform(0.45, 0.9, 64).astype(np.float32))
    bi = (book + row.long() * 7) % 64
    color = colors[bi].permute(2, 0, 1) * spine[None]
    books = (in_row > 0.9 - heights[bi]) & (in_row < 0.9)
    out = torch.where(books[None], color, wood(rng, h, w) * 0.45)
    board = in_row >= 0.9
    return torch.where(board[None], wood(rng, h, w), out)


def posters(canvas: Tensor, rng: np.random.Generator, count: int) -> Tensor:
    """Hang framed posters on a wall: a picture made of noise and lines of text-like dashes."""
    _, h, w = canvas.shape
    xs, ys = _grid(h, w)
    out = canvas.clone()
    for _ in range(count):
        pw, ph = rng.uniform(0.12, 0.3) * w, rng.uniform(0.15, 0.45) * h
        x0, y0 = rng.uniform(0, w - pw), rng.uniform(0, h * 0.6)
        inside = ((xs > x0) & (xs < x0 + pw) & (ys > y0) & (ys < y0 + ph))[None]
        frame = ((xs > x0 - 2) & (xs < x0 + pw + 2) & (ys > y0 - 2) & (ys < y0 + ph + 2))[None]
        paper = hsv(rng.random(), rng.uniform(0.0, 0.2), rng.uniform(0.8, 0.97))
        picture = _mix(_palette(rng, 1, (0.4, 0.9), (0.3, 0.9))[0][:, None, None],
                       _palette(rng, 1, (0.4, 0.9), (0.3, 0.9))[0][:, None, None], fbm(rng, h, w, 6, 3))
        split = y0 + ph * rng.uniform(0.4, 0.6)
        line = rng.uniform(3, 5)
        words = P.sin(xs * rng.uniform(0.8, 1.3) + torch.floor(ys / line) * 7.0) > rng.uniform(-0.3, 0.2)
        text = (P.mod(ys - split, line) < line * 0.5) & words & (xs > x0 + 3) & (xs < x0 + pw - 3) & (
            ys > split + 2) & (ys < y0 + ph - 2)
        page = torch.where((ys < split)[None], picture, paper[:, None, None].expand(3, h, w))
        page = torch.where(text[None], torch.full_like(page, 0.15), page)
        out = torch.where(inside, page, torch.where(frame, torch.full_like(out, 0.12), out))
    return out


def shapes_layer(canvas: Tensor, rng: np.random.Generator, count: int, blur: float, small: bool = False) -> Tensor:
    """Paint ``count`` random soft shapes (frames, lamps, plants, bokeh) over the canvas."""
    _, h, w = canvas.shape
    xs, ys = _grid(h, w)
    layer = canvas.clone()
    colors = _palette(rng, count, (0.2, 0.9), (0.2, 1.0))
    mottle = 0.8 + 0.2 * fbm(rng, h, w, 8, 2)
    for i in range(count):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        size = rng.uniform(0.02, 0.08) * w if small else rng.uniform(0.04, 0.22) * w
        kind = rng.integers(0, 3)
        if kind == 0:
            d = P.hypot(xs - cx, (ys - cy) * rng.uniform(0.6, 1.6)) - size
        elif kind == 1:
            ax, ay = size, size * rng.uniform(0.4, 2.0)
            d = torch.maximum((xs - cx).abs() - ax, (ys - cy).abs() - ay)
        else:
            d = (P.hypot(xs - cx, ys - cy) - size).abs() - size * 0.15
        alpha = P.sigmoid(-d / 0.8)[None] * rng.uniform(0.6, 1.0)
        shade = mottle if i % 3 == 0 else 1.0
        layer = _mix(layer, colors[i][:, None, None] * shade, alpha)
    if blur > 0:
        k = int(2 * math.ceil(2.5 * blur) + 1)
        layer = P.gaussian_blur(layer[None], k, blur)[0]
    return layer


def make_scene(rng: np.random.Generator, h: int, w: int, clutter: bool) -> tuple[Tensor, str]:
    """A background canvas (3, h, w) in [0, 1] and the name of its scene type."""
    kind = str(rng.choice(["room", "shelf", "outdoor", "bricks"], p=[0.4, 0.2, 0.2, 0.2] if not clutter
                          else [0.25, 0.45, 0.1, 0.2]))
    horizon = rng.uniform(0.45, 0.75) * h
    xs, ys = _grid(h, w)
    below = (ys > horizon)[None]
    if kind == "room":
        top = posters(wall(rng, h, w), rng, int(rng.integers(1, 4)))
        top = shapes_layer(top, rng, int(rng.integers(1, 4)), blur=0.0)
        ground = wood(rng, h, w) if rng.random() < 0.5 else floor_tiles(rng, h, w, horizon)
        canvas = torch.where(below, ground, top)
    elif kind == "shelf":
        canvas = shelf(rng, h, w)
    elif kind == "outdoor":
        canvas = torch.where((ys > horizon * 0.55)[None], foliage(rng, h, w), sky(rng, h, w))
        ground = floor_tiles(rng, h, w, horizon) if rng.random() < 0.5 else foliage(rng, h, w) * 0.8
        canvas = torch.where(below, ground, canvas)
    else:
        wall_part = posters(bricks(rng, h, w), rng, int(rng.integers(0, 3)))
        canvas = torch.where(below, floor_tiles(rng, h, w, horizon), wall_part)
    shadow = 1 - 0.25 * P.exp(-((ys - horizon) / 6).clamp(min=0)) * below
    canvas = canvas * shadow
    blur = float(rng.uniform(1.5, 3.0))
    canvas = shapes_layer(canvas, rng, int(rng.integers(1, 4)), blur=blur)
    if clutter:
        canvas = shapes_layer(canvas, rng, int(rng.integers(14, 26)), blur=0.0, small=True)
        canvas = canvas * (0.75 + 0.5 * fbm(rng, h, w, 28, 2))
    light = 0.8 + 0.35 * fbm(rng, h, w, 1.5, 2)
    vignette = 1 - 0.25 * (((xs / w - 0.5) ** 2 + (ys / h - 0.5) ** 2) * 2)
    grain = torch.from_numpy(rng.normal(0, 0.012, (3, h, w)).astype(np.float32))
    canvas = canvas * light * vignette[None] + grain
    return P.gaussian_blur(canvas[None].clamp(0, 1), 3, 0.45)[0], kind


def object_texture(rng: np.random.Generator, size: int = 64) -> Tensor:
    """A surface texture (3, size, size) for opaque bodies: stripes, dots, checks, noise or a label."""
    xs, ys = _grid(size, size)
    a, b = _palette(rng, 2, (0.4, 0.95), (0.35, 1.0))
    kind = rng.integers(0, 5)
    if kind == 0:
        period = rng.uniform(6, 16)
        t = (P.sin((xs * rng.uniform(-1, 1) + ys) * 2 * math.pi / period) > 0).float()
    elif kind == 1:
        cell = rng.uniform(8, 16)
        fx, fy = P.mod(xs / cell, 1) - 0.5, P.mod(ys / cell, 1) - 0.5
        t = (P.hypot(fx, fy) < 0.28).float()
    elif kind == 2:
        cell = rng.uniform(8, 20)
        t = P.mod(torch.floor(xs / cell) + torch.floor(ys / cell), 2)
    elif kind == 3:
        t = (fbm(rng, size, size, 4, 4)[0] > 0.5).float() * 0.7 + 0.3 * fbm(rng, size, size, 16, 2)[0]
    else:
        t = ((ys > size * 0.35) & (ys < size * 0.65)).float()
    color = _mix(a[:, None, None], b[:, None, None], t[None])
    return (color * (0.85 + 0.15 * fbm(rng, size, size, 8, 2))).clamp(0, 1)
