"""Contact sheets: a PNG grid of frames with the ground-truth box drawn, to see what was rendered."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ...errors import MissingFileError


def _flags(path: Path, n: int) -> np.ndarray:
    if not path.exists():
        return np.zeros(n, dtype=bool)
    return np.array([int(x) for x in path.read_text().strip().split(",")], dtype=bool)


def _sequences(root: Path) -> list[tuple[str, list[str]]]:
    manifest = root / "manifest.json"
    if manifest.exists():
        data = json.loads(manifest.read_text())
        return [(e["path"], e["attributes"]) for e in data["sequences"]]
    return [(p.parent.relative_to(root).as_posix(), []) for p in sorted(root.glob("*/*/img"))]


def contact_sheet(root: str | os.PathLike[str], out_path: str | os.PathLike[str],
                  sequences: Sequence[str] | None = None, frames_per_sequence: int = 4,
                  max_sequences: int = 16, columns: int = 2) -> Path:
    """Draw frames of several sequences with their ground-truth boxes into one PNG, so a person can check them.

    ``sequences``: folders under ``root`` such as ``"Beaker/Beaker_1"`` (default: the first of each class).
    """
    root = Path(root)
    known = _sequences(root)
    if not known:
        raise MissingFileError(f"no sequences under {root}; expected <Class>/<Class>_<N>/img/*.jpg")
    by_path = dict(known)
    if sequences is None:
        seen: set[str] = set()
        chosen = []
        for path, _ in known:
            cls = path.split("/")[0]
            if cls not in seen:
                seen.add(cls)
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
        images = sorted((folder / "img").glob("*.jpg"))
        boxes = np.loadtxt(folder / "groundtruth.txt", delimiter=",", ndmin=2)
        foc = _flags(folder / "full_occlusion.txt", len(images))
        ov = _flags(folder / "out_of_view.txt", len(images))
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
            cv2.rectangle(img, (int(x - 1), int(y - 1)), (int(x + w - 2), int(y + h - 2)), color, 1)
            tag = f"#{i + 1}" + (" FOC" if foc[i] else "") + (" OV" if ov[i] else "")
            cv2.putText(img, tag, (3, img.shape[0] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1,
                        cv2.LINE_AA)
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
