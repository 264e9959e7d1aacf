"""Write a synthetic benchmark to disk in TOTB's layout, atomically per sequence and resumably."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import shutil
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from ...errors import FusionAdapterError
from ...fileio import atomic_write_text
from .presets import SynthPreset, get_preset
from .scene import ATTRIBUTES, TRANSPARENT_CLASSES, RenderedSequence, render_sequence

MANIFEST = "manifest.json"
PARTIAL = ".partial"


def sequence_rng(preset: SynthPreset, seed: int, class_name: str, index: int) -> np.random.Generator:
    """The random generator of one sequence: independent of which other sequences are rendered."""
    key = f"{preset.stream}/{preset.width}x{preset.height}/{seed}/{class_name}/{index}".encode()
    return np.random.default_rng(int.from_bytes(hashlib.sha256(key).digest()[:16], "little"))


def sequence_names(preset: SynthPreset, classes: Sequence[str] | None = None) -> list[tuple[str, int]]:
    """(class, index) of every sequence of the preset, optionally only for some classes."""
    wanted = list(preset.transparent_classes) + list(preset.opaque_classes)
    if classes is not None:
        unknown = [c for c in classes if c not in wanted]
        if unknown:
            raise FusionAdapterError(
                f"classes {unknown} are not in preset {preset.name!r}; its classes: {', '.join(wanted)}"
            )
        wanted = [c for c in wanted if c in set(classes)]
    out = []
    for name in wanted:
        count = preset.sequences_per_class if name in TRANSPARENT_CLASSES else preset.opaque_sequences_per_class
        out.extend((name, i) for i in range(1, count + 1))
    return out


def _line(values: np.ndarray) -> str:
    return ",".join(str(int(v)) for v in values) + "\n"


def write_sequence(seq: RenderedSequence, folder: Path, jpeg_quality: int) -> None:
    """Write frames, masks and the TOTB annotation files of one sequence into ``folder``."""
    (folder / "img").mkdir(parents=True)
    (folder / "mask").mkdir()
    for i, (frame, mask) in enumerate(zip(seq.frames, seq.masks), start=1):
        if not cv2.imwrite(str(folder / "img" / f"{i:05d}.jpg"), frame[..., ::-1],
                           [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]):
            raise OSError(f"could not write {folder / 'img' / f'{i:05d}.jpg'}")
        cv2.imwrite(str(folder / "mask" / f"{i:05d}.png"), mask, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    (folder / "groundtruth.txt").write_text("".join(_line(b) for b in seq.boxes))
    (folder / "full_occlusion.txt").write_text(_line(seq.full_occlusion))
    (folder / "out_of_view.txt").write_text(_line(seq.out_of_view))
    (folder / "attributes.txt").write_text(_line(np.array([seq.attributes[a] for a in ATTRIBUTES])))


def _entry_from_files(folder: Path, class_name: str, root: Path) -> dict[str, Any]:
    values = [int(x) for x in (folder / "attributes.txt").read_text().strip().split(",")]
    return {"name": folder.name, "class": class_name, "path": folder.relative_to(root).as_posix(),
            "kind": "transparent" if class_name in TRANSPARENT_CLASSES else "opaque",
            "frames": len(list((folder / "img").glob("*.jpg"))),
            "attributes": [a for a, v in zip(ATTRIBUTES, values) if v], "render_seconds": None}


def _write_json(path: Path, data: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")


def _render_one(preset: SynthPreset, seed: int, class_name: str, index: int, root: Path) -> dict[str, Any]:
    """Render, write and move into place one sequence; return its manifest entry."""
    name = f"{class_name}_{index}"
    final = root / class_name / name
    rel = final.relative_to(root).as_posix()
    t0 = time.perf_counter()
    rng = sequence_rng(preset, seed, class_name, index)
    n = int(rng.integers(preset.min_frames, preset.max_frames + 1))
    seq = render_sequence(class_name, preset.width, preset.height, n, rng)
    tmp = root / PARTIAL / name
    if tmp.exists():
        shutil.rmtree(tmp)
    write_sequence(seq, tmp, preset.jpeg_quality)
    final.parent.mkdir(exist_ok=True)
    os.replace(tmp, final)
    return {"name": name, "class": class_name, "path": rel,
            "kind": "transparent" if class_name in TRANSPARENT_CLASSES else "opaque",
            "frames": n, "attributes": [a for a in ATTRIBUTES if seq.attributes[a]],
            "render_seconds": round(time.perf_counter() - t0, 3), **seq.info}


def render_benchmark(out_dir: str | os.PathLike[str], preset: str | SynthPreset = "totb-mini", seed: int = 0,
                     classes: Sequence[str] | None = None, workers: int | None = None,
                     progress: bool = True) -> dict[str, Any]:
    """Render a TOTB-layout benchmark into ``out_dir`` (resuming what is there) and return its manifest.

    Sequences are renamed into place when complete; ``workers`` processes (default up to 2) never change the bytes.
    """
    from ... import __version__

    preset = get_preset(preset)
    workers = min(2, os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise FusionAdapterError(f"workers must be at least 1, got {workers}")
    root = Path(out_dir)
    todo = sequence_names(preset, classes)
    root.mkdir(parents=True, exist_ok=True)
    manifest_path = root / MANIFEST
    previous: dict[str, dict[str, Any]] = {}
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        if old.get("preset") != preset.to_dict() or old.get("seed") != seed:
            raise FusionAdapterError(
                f"{root} already holds a benchmark of preset {old.get('preset', {}).get('name')!r} "
                f"seed {old.get('seed')}; rerun with those, or choose another --out (or delete it)"
            )
        previous = {e["path"]: e for e in old.get("sequences", [])}
    manifest: dict[str, Any] = {"format": "totb", "preset": preset.to_dict(), "seed": seed,
                                "library_version": __version__, "attributes_order": list(ATTRIBUTES),
                                "status": "incomplete", "sequences": list(previous.values())}
    _write_json(manifest_path, manifest)
    entries: dict[str, dict[str, Any]] = dict(previous)
    missing = []
    for class_name, index in todo:
        final = root / class_name / f"{class_name}_{index}"
        if final.exists():
            entries.setdefault(final.relative_to(root).as_posix(), _entry_from_files(final, class_name, root))
        else:
            missing.append((class_name, index))
    start = time.perf_counter()
    bar = tqdm(total=len(todo), initial=len(todo) - len(missing), desc=f"synth {preset.name}", unit="seq",
               disable=not progress)
    if workers == 1 or len(missing) <= 1:
        for class_name, index in missing:
            entry = _render_one(preset, seed, class_name, index, root)
            entries[entry["path"]] = entry
            bar.update()
    else:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(missing)), mp_context=context) as pool:
            futures = [pool.submit(_render_one, preset, seed, c, i, root) for c, i in missing]
            for future in as_completed(futures):
                entry = future.result()
                entries[entry["path"]] = entry
                bar.update()
    bar.close()
    partial = root / PARTIAL
    if partial.exists() and not any(partial.iterdir()):
        partial.rmdir()
    manifest["sequences"] = sorted(entries.values(), key=lambda e: e["path"])
    manifest["status"] = "complete"
    manifest["rendered_this_run"] = len(missing)
    manifest["render_seconds_this_run"] = round(time.perf_counter() - start, 3)
    manifest["workers"] = workers
    _write_json(manifest_path, manifest)
    return manifest
