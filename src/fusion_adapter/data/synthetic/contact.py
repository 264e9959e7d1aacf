"""Contact sheets: a PNG grid of frames with the ground-truth box drawn (and depth or infrared below, if rendered)."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ...errors import MissingFileError
from ..multimodal import ThermalPreprocessing, read_infrared_offset, register


def _flags(folder: Path, totb: str, vot: str, n: int) -> np.ndarray:
    """Per-frame flags from TOTB's one comma-separated line or a VOT-style tag file (one value per line)."""
    for path in (folder / totb, folder / vot):
        if path.exists():
            return np.array([int(x) for x in path.read_text().replace(",", " ").split()], dtype=bool)
    return np.zeros(n, dtype=bool)


def _sequences(root: Path) -> list[tuple[str, list[str], str]]:
    """(folder, labels, group) of every sequence; the default sheet shows the first of each group."""
    manifest = root / "manifest.json"
    if manifest.exists():
        data = json.loads(manifest.read_text())
        out = []
        for e in data["sequences"]:
            condition = e.get("condition", "camouflaged" if e.get("camouflage") else "ordinary")
            label = [] if condition == "ordinary" else ["camouflage" if condition == "camouflaged" else condition]
            out.append((e["path"], e["attributes"] + label, e["class"] + ("" if not label else f"/{label[0]}")))
        return out
    found = sorted(root.glob("*/*/img")) + sorted(root.glob("*/color")) + sorted(root.glob("*/visible"))
    return [(p.parent.relative_to(root).as_posix(), [], p.parent.relative_to(root).parts[0]) for p in found]


def _depth_tile(path: Path) -> np.ndarray:
    """A 16-bit depth frame (mm) as a JET image, near blue to far red, holes black."""
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float64)
    valid = depth > 0
    scaled = np.zeros(depth.shape, np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        scaled[valid] = np.clip(1 + 254 * (depth[valid] - lo) / max(hi - lo, 1.0), 1, 255).astype(np.uint8)
    tile = cv2.applyColorMap(scaled, cv2.COLORMAP_JET)
    tile[~valid] = 0
    return tile


def _infrared_tile(path: Path, offset: tuple[int, int] | None) -> np.ndarray:
    """An infrared frame registered to the colour frame and scaled as the RGB-T readers scale it, in grey."""
    options = ThermalPreprocessing()
    raw = options.decode(path, "frame")
    grey = options.prepare(raw if offset is None else register(raw, offset), "frame")
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def contact_sheet(root: str | os.PathLike[str], out_path: str | os.PathLike[str],
                  sequences: Sequence[str] | None = None, frames_per_sequence: int = 4,
                  max_sequences: int = 16, columns: int = 2) -> Path:
    """Draw frames of several sequences with their ground-truth boxes into one PNG, so a person can check them.

    ``sequences``: folders under ``root`` such as ``"Beaker/Beaker_1"`` (default: the first of each class).
    """
    root = Path(root)
    known = _sequences(root)
    if not known:
        raise MissingFileError(f"no sequences under {root}; expected <Class>/<Class>_<N>/img/*.jpg "
                               "or <Sequence>/color/*.jpg")
    by_path = {path: labels for path, labels, _ in known}
    if sequences is None:
        seen: set[str] = set()
        chosen = []
        for path, _, group in known:
            if group not in seen:
                seen.add(group)
                chosen.append(path)
        chosen = chosen[:max_sequences]
    else:
        missing = [s for s in sequences if s not in by_path]
        if missing:
            raise MissingFileError(f"sequences {missing} not found under {root}")
        chosen = list(sequences)
    strips = []
    for path in chosen:
        folder = root / path
        frames = next(folder / f for f in ("img", "color", "visible") if (folder / f).is_dir())
        images = sorted(frames.glob("*.jpg"))
        depths = sorted((folder / "depth").glob("*.png"))
        infrared = sorted((folder / "infrared").glob("*.png"))
        offset = read_infrared_offset(folder) if infrared else None
        truth = folder / "groundtruth.txt" if (folder / "groundtruth.txt").exists() else folder / "init.txt"
        boxes = np.loadtxt(truth, delimiter=",", ndmin=2)
        foc = _flags(folder, "full_occlusion.txt", "full-occlusion.tag", len(images))
        ov = _flags(folder, "out_of_view.txt", "out-of-frame.tag", len(images))
        picks = np.linspace(0, len(images) - 1, frames_per_sequence).round().astype(int)
        flagged = np.nonzero(foc | ov)[0]
        if len(flagged) and frames_per_sequence > 2:
            picks[-2] = flagged[len(flagged) // 2]
            picks = np.sort(picks)
        tiles = []
        for i in picks:
            img = cv2.imread(str(images[i]))
            x, y, w, h = boxes[i]
            hidden = bool(foc[i] or ov[i])
            color = (0, 150, 255) if hidden else (60, 230, 60)
            if np.isfinite(boxes[i]).all() and w > 0:  # DepthTrack's NaN row, LasHeR's 0,0,0,0: target absent
                cv2.rectangle(img, (int(x - 1), int(y - 1)), (int(x + w - 2), int(y + h - 2)), color, 1)
            tag = f"#{i + 1}" + (" FOC" if foc[i] else "") + (" OV" if ov[i] else "")
            cv2.putText(img, tag, (3, img.shape[0] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1,
                        cv2.LINE_AA)
            if len(depths) == len(images):
                img = np.concatenate([img, _depth_tile(depths[i])], axis=0)
            elif len(infrared) == len(images):
                img = np.concatenate([img, _infrared_tile(infrared[i], offset)], axis=0)
            tiles.append(img)
        strip = np.concatenate(tiles, axis=1)
        label = np.full((16, strip.shape[1], 3), 32, np.uint8)
        text = f"{folder.name}  {' '.join(by_path.get(path, []))}"
        cv2.putText(label, text, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        strips.append(np.concatenate([label, strip], axis=0))
    width = max(s.shape[1] for s in strips)
    height = max(s.shape[0] for s in strips)
    strips = [cv2.copyMakeBorder(s, 0, height - s.shape[0] + 4, 0, width - s.shape[1] + 4, cv2.BORDER_CONSTANT)
              for s in strips]
    while len(strips) % columns:
        strips.append(np.zeros_like(strips[0]))
    rows = [np.concatenate(strips[r:r + columns], axis=1) for r in range(0, len(strips), columns)]
    sheet = np.concatenate(rows, axis=0)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_path), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"could not write contact sheet {out_path}")
    return out_path
