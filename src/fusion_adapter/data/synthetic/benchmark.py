"""Write a synthetic benchmark to disk in TOTB's (or DepthTrack's) layout, atomically per sequence and resumably."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import shutil
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from tqdm import tqdm

from ...errors import FusionAdapterError
from ...fileio import atomic_write_text
from ..multimodal import INFRARED_OFFSET
from .presets import SynthPreset, get_preset
from .scene import ATTRIBUTES, TRANSPARENT_CLASSES, RenderedSequence, render_sequence

MANIFEST = "manifest.json"
PARTIAL = ".partial"
CAMOUFLAGE_LIST = "camouflage.txt"
LOW_LIGHT_LIST = "low_light.txt"
SEQUENCE_LIST = "list.txt"
#: Where each layout keeps a sequence's colour frames.
FRAME_FOLDERS = {"totb": "img", "depthtrack": "color", "lasher": "visible"}
#: The colour frames' conditions and the prefix of their sequences' names (ordinary sequences have none).
CONDITION_PREFIXES = {"ordinary": "", "camouflaged": "Camo", "low-light": "LowLight"}


class SequenceKey(NamedTuple):
    """One sequence of a preset: its class, its number within the class and the colour frames' condition
    (``"ordinary"``, ``"camouflaged"`` or ``"low-light"``)."""

    class_name: str
    index: int
    condition: str = "ordinary"

    @property
    def camouflaged(self) -> bool:
        return self.condition == "camouflaged"

    @property
    def low_light(self) -> bool:
        return self.condition == "low-light"

    @property
    def stem(self) -> str:
        """The class part of the name and of the random key: ``Camo<Class>``, ``LowLight<Class>`` or ``<Class>``."""
        return f"{CONDITION_PREFIXES[self.condition]}{self.class_name}"

    @property
    def name(self) -> str:
        """The sequence's folder name: ``<Class>_<N>``, ``Camo<Class>_<N>`` or ``LowLight<Class>_<N>``."""
        return f"{self.stem}_{self.index}"


def sequence_rng(preset: SynthPreset, seed: int, class_name: str, index: int, purpose: str = "") -> np.random.Generator:
    """The random generator of one sequence: independent of which other sequences are rendered.

    ``purpose`` (e.g. ``"depth"``) keys a separate generator of the same sequence, so that optional extras never
    draw from, and so never change, the generator of the RGB frames.
    """
    key = f"{preset.stream}/{preset.width}x{preset.height}/{seed}/{class_name}/{index}" + (
        f"/{purpose}" if purpose else "")
    return np.random.default_rng(int.from_bytes(hashlib.sha256(key.encode()).digest()[:16], "little"))


def sequence_names(preset: SynthPreset, classes: Sequence[str] | None = None) -> list[tuple[str, int]]:
    """(class, index) of every ordinary sequence of the preset, optionally only for some classes.

    Camouflaged sequences are not listed here; ``planned_sequences`` lists every sequence.
    """
    return [(key.class_name, key.index) for key in planned_sequences(preset, classes) if not key.camouflaged]


def planned_sequences(preset: SynthPreset, classes: Sequence[str] | None = None) -> list[SequenceKey]:
    """Every sequence of the preset (per class: the ordinary ones, then the camouflaged, then the low-light ones),
    optionally for some classes only."""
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
        out.extend(SequenceKey(name, i) for i in range(1, count + 1))
        out.extend(SequenceKey(name, i, "camouflaged") for i in range(1, preset.camouflaged_per_class + 1))
        out.extend(SequenceKey(name, i, "low-light") for i in range(1, preset.low_light_per_class + 1))
    return out


def _line(values: np.ndarray) -> str:
    return ",".join(str(int(v)) for v in values) + "\n"


def _masks(seq: RenderedSequence, mask: str) -> np.ndarray:
    if mask == "target" and seq.target_masks is not None:
        return seq.target_masks
    return seq.masks


def _imwrite(path: Path, image: np.ndarray, jpeg_quality: int) -> None:
    """An RGB frame as JPEG (``.jpg``), or a mask, depth or infrared frame as a PNG of its own bit depth."""
    jpeg = path.suffix == ".jpg"
    options = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if jpeg else [cv2.IMWRITE_PNG_COMPRESSION, 1]
    if not cv2.imwrite(str(path), image[..., ::-1] if jpeg else image, options):
        raise OSError(f"could not write {path}")


def _write_attributes(seq: RenderedSequence, folder: Path) -> None:
    (folder / "attributes.txt").write_text(_line(np.array([seq.attributes[a] for a in ATTRIBUTES])))


def _write_frames(seq: RenderedSequence, folder: Path, jpeg_quality: int, mask: str, rgb: str, digits: int) -> None:
    """RGB frames (JPEG) in ``rgb/``, masks (8-bit PNG 0/255) in ``mask/`` and depth (16-bit PNG, mm) in ``depth/``."""
    (folder / rgb).mkdir(parents=True)
    (folder / "mask").mkdir()
    if seq.depth is not None:
        (folder / "depth").mkdir()
    for i, (frame, mask_image) in enumerate(zip(seq.frames, _masks(seq, mask)), start=1):
        stem = f"{i:0{digits}d}"
        _imwrite(folder / rgb / f"{stem}.jpg", frame, jpeg_quality)
        _imwrite(folder / "mask" / f"{stem}.png", mask_image, jpeg_quality)
        if seq.depth is not None:
            _imwrite(folder / "depth" / f"{stem}.png", seq.depth[i - 1], jpeg_quality)
    _write_attributes(seq, folder)


def write_sequence(seq: RenderedSequence, folder: Path, jpeg_quality: int, mask: str = "transparent") -> None:
    """Write frames, masks (and depth, if rendered) and the TOTB annotation files of one sequence into ``folder``."""
    _write_frames(seq, folder, jpeg_quality, mask, "img", 5)
    (folder / "groundtruth.txt").write_text("".join(_line(b) for b in seq.boxes))
    (folder / "full_occlusion.txt").write_text(_line(seq.full_occlusion))
    (folder / "out_of_view.txt").write_text(_line(seq.out_of_view))


def _tag(values: np.ndarray) -> str:
    return "".join(f"{int(v)}\n" for v in values)


def write_depthtrack_sequence(seq: RenderedSequence, folder: Path, jpeg_quality: int, camouflaged: bool,
                              mask: str = "target") -> None:
    """Write one sequence in DepthTrack's layout: ``color/``, ``depth/``, ``groundtruth.txt`` (NaN rows where the
    target is absent), VOT-style per-frame ``.tag`` files (``camouflage.tag`` among them), plus ``mask/`` and
    TOTB's ``attributes.txt``."""
    if seq.depth is None:
        raise FusionAdapterError("the depthtrack layout needs depth frames: render with a depth generator")
    _write_frames(seq, folder, jpeg_quality, mask, "color", 8)
    absent = seq.full_occlusion | seq.out_of_view
    (folder / "groundtruth.txt").write_text("".join("nan,nan,nan,nan\n" if gone else _line(b)
                                                    for b, gone in zip(seq.boxes, absent)))
    (folder / "full-occlusion.tag").write_text(_tag(seq.full_occlusion))
    (folder / "out-of-frame.tag").write_text(_tag(seq.out_of_view))
    (folder / "camouflage.tag").write_text(_tag(np.full(len(seq.frames), camouflaged)))


def write_lasher_sequence(seq: RenderedSequence, folder: Path, jpeg_quality: int, mask: str = "target") -> None:
    """Write one sequence in LasHeR's layout: ``visible/v000000.jpg``, ``infrared/i000000.png`` (16-bit raw counts,
    offset from the colour camera by ``infrared_offset.txt``), ``init.txt`` (one box per frame pair, 0,0,0,0 where
    the target is absent, as LasHeR marks it), plus ``mask/000000.png`` and TOTB's ``attributes.txt``."""
    if seq.infrared is None:
        raise FusionAdapterError("the lasher layout needs infrared frames: render with a thermal generator")
    for sub in ("visible", "infrared", "mask"):
        (folder / sub).mkdir(parents=True)
    for i, (frame, infrared, mask_image) in enumerate(zip(seq.frames, seq.infrared, _masks(seq, mask))):
        _imwrite(folder / "visible" / f"v{i:06d}.jpg", frame, jpeg_quality)
        _imwrite(folder / "infrared" / f"i{i:06d}.png", infrared, jpeg_quality)
        _imwrite(folder / "mask" / f"{i:06d}.png", mask_image, jpeg_quality)
    absent = seq.full_occlusion | seq.out_of_view
    (folder / "init.txt").write_text("".join("0,0,0,0\n" if gone else _line(b) for b, gone in zip(seq.boxes, absent)))
    (folder / INFRARED_OFFSET).write_text(_line(np.array(seq.info["thermal"]["offset_px"])))
    _write_attributes(seq, folder)


def _final(preset: SynthPreset, root: Path, key: SequenceKey) -> Path:
    """Where a complete sequence lives: ``<root>/<Class>/<name>`` (TOTB) or ``<root>/<name>`` (DepthTrack, LasHeR)."""
    return root / key.class_name / key.name if preset.layout == "totb" else root / key.name


def _entry(preset: SynthPreset, key: SequenceKey, folder: Path, root: Path, frames: int,
           attributes: list[str], render_seconds: float | None) -> dict[str, Any]:
    entry = {"name": key.name, "class": key.class_name, "path": folder.relative_to(root).as_posix(),
             "kind": "transparent" if key.class_name in TRANSPARENT_CLASSES else "opaque", "frames": frames,
             "attributes": attributes, "render_seconds": render_seconds}
    if preset.extended:
        entry["camouflage"] = key.camouflaged
    if preset.low_light_per_class:
        entry["condition"] = key.condition
    return entry


def _entry_from_files(preset: SynthPreset, key: SequenceKey, folder: Path, root: Path) -> dict[str, Any]:
    values = [int(x) for x in (folder / "attributes.txt").read_text().strip().split(",")]
    frames = len(list((folder / FRAME_FOLDERS[preset.layout]).glob("*.jpg")))
    return _entry(preset, key, folder, root, frames, [a for a, v in zip(ATTRIBUTES, values) if v], None)


def _write_json(path: Path, data: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")


def render_key(preset: SynthPreset, seed: int, key: SequenceKey) -> RenderedSequence:
    """Render one sequence of a preset in memory, exactly as ``render_benchmark`` writes it."""
    rng = sequence_rng(preset, seed, key.stem, key.index)
    n = int(rng.integers(preset.min_frames, preset.max_frames + 1))

    def extra(purpose: str, wanted: bool) -> np.random.Generator | None:
        return sequence_rng(preset, seed, key.stem, key.index, purpose) if wanted else None

    return render_sequence(key.class_name, preset.width, preset.height, n, rng, depth_rng=extra("depth", preset.depth),
                           camouflage_rng=extra("camouflage", key.camouflaged),
                           thermal_rng=extra("thermal", preset.thermal),
                           low_light_rng=extra("low-light", key.low_light))


def _render_one(preset: SynthPreset, seed: int, key: SequenceKey, root: Path) -> dict[str, Any]:
    """Render, write and move into place one sequence; return its manifest entry."""
    final = _final(preset, root, key)
    t0 = time.perf_counter()
    seq = render_key(preset, seed, key)
    tmp = root / PARTIAL / key.name
    if tmp.exists():
        shutil.rmtree(tmp)
    if preset.layout == "depthtrack":
        write_depthtrack_sequence(seq, tmp, preset.jpeg_quality, key.camouflaged, preset.mask)
    elif preset.layout == "lasher":
        write_lasher_sequence(seq, tmp, preset.jpeg_quality, preset.mask)
    else:
        write_sequence(seq, tmp, preset.jpeg_quality, preset.mask)
    final.parent.mkdir(exist_ok=True)
    os.replace(tmp, final)
    entry = _entry(preset, key, final, root, len(seq.frames), [a for a in ATTRIBUTES if seq.attributes[a]],
                   round(time.perf_counter() - t0, 3))
    return {**entry, **seq.info}


def _write_lists(preset: SynthPreset, root: Path, entries: list[dict[str, Any]]) -> None:
    """The benchmark-level lists: ``list.txt`` (DepthTrack and LasHeR layouts), ``camouflage.txt`` and
    ``low_light.txt`` (the names of those sequences)."""
    if preset.layout != "totb":
        atomic_write_text(root / SEQUENCE_LIST, "".join(f"{e['path']}\n" for e in entries))
    if preset.camouflaged_per_class:
        atomic_write_text(root / CAMOUFLAGE_LIST, "".join(f"{e['path']}\n" for e in entries if e.get("camouflage")))
    if preset.low_light_per_class:
        atomic_write_text(root / LOW_LIGHT_LIST,
                          "".join(f"{e['path']}\n" for e in entries if e.get("condition") == "low-light"))


def _read_manifest(path: Path) -> dict[str, Any]:
    """A render's manifest, or an error naming the damaged file and the fix (a render resumes from it)."""
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        manifest = exc
    fields_fit = isinstance(manifest, dict) and isinstance(manifest.get("sequences", []), list)
    if not fields_fit or not isinstance(manifest.get("preset", {}), dict):
        raise FusionAdapterError(
            f"{path} is damaged ({manifest if isinstance(manifest, Exception) else 'not a render manifest'}), so the "
            "render cannot resume: delete its folder and render again, or choose another --out"
        )
    return manifest


def render_benchmark(out_dir: str | os.PathLike[str], preset: str | SynthPreset = "totb-mini", seed: int = 0,
                     classes: Sequence[str] | None = None, workers: int | None = None,
                     progress: bool = True) -> dict[str, Any]:
    """Render a TOTB-layout (or DepthTrack- or LasHeR-layout) benchmark into ``out_dir`` (resuming a render of the
    same preset and seed there); return its manifest. A folder that holds anything else is refused, so a render
    never writes over a dataset.

    Sequences are renamed into place when complete; ``workers`` processes (default up to 2) never change the bytes.
    """
    from ... import __version__

    preset = get_preset(preset)
    workers = min(2, os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise FusionAdapterError(f"workers must be at least 1, got {workers}")
    root = Path(out_dir)
    todo = planned_sequences(preset, classes)
    manifest_path = root / MANIFEST
    foreign = sorted(p.name for p in root.iterdir() if not p.name.startswith(".")) if root.is_dir() else []
    if foreign and not manifest_path.exists():
        raise FusionAdapterError(
            f"{root} is not empty and is no synthetic render (it has no {MANIFEST}; it holds {', '.join(foreign[:4])}"
            f"{' ...' if len(foreign) > 4 else ''}): rendering there could adopt or rewrite a dataset's files (its "
            "sequence lists); render into an empty or new folder"
        )
    root.mkdir(parents=True, exist_ok=True)
    previous: dict[str, dict[str, Any]] = {}
    if manifest_path.exists():
        old = _read_manifest(manifest_path)
        if old.get("preset") != preset.to_dict() or old.get("seed") != seed:
            raise FusionAdapterError(
                f"{root} already holds a benchmark of preset {old.get('preset', {}).get('name')!r} "
                f"seed {old.get('seed')}; rerun with those, or choose another --out (or delete it)"
            )
        previous = {e["path"]: e for e in old.get("sequences", [])}
    manifest: dict[str, Any] = {"format": preset.layout, "preset": preset.to_dict(), "seed": seed,
                                "library_version": __version__, "attributes_order": list(ATTRIBUTES),
                                "status": "incomplete", "sequences": list(previous.values())}
    _write_json(manifest_path, manifest)
    entries: dict[str, dict[str, Any]] = dict(previous)
    missing = []
    for key in todo:
        final = _final(preset, root, key)
        if final.exists():
            entries.setdefault(final.relative_to(root).as_posix(), _entry_from_files(preset, key, final, root))
        else:
            missing.append(key)
    start = time.perf_counter()
    bar = tqdm(total=len(todo), initial=len(todo) - len(missing), desc=f"synth {preset.name}", unit="seq",
               disable=not progress)
    if workers == 1 or len(missing) <= 1:
        for key in missing:
            entry = _render_one(preset, seed, key, root)
            entries[entry["path"]] = entry
            bar.update()
    else:
        context = multiprocessing.get_context("spawn")
        try:
            with ProcessPoolExecutor(max_workers=min(workers, len(missing)), mp_context=context) as pool:
                futures = [pool.submit(_render_one, preset, seed, key, root) for key in missing]
                for future in as_completed(futures):
                    entry = future.result()
                    entries[entry["path"]] = entry
                    bar.update()
        except BrokenProcessPool:
            raise FusionAdapterError(
                "a rendering worker process died before it finished (the sequences finished so far are kept). In a "
                "script, call render_benchmark under `if __name__ == \"__main__\":`: workers are started with "
                "'spawn' and import the script again; or pass workers=1"
            ) from None
    bar.close()
    partial = root / PARTIAL
    if partial.exists() and not any(partial.iterdir()):
        partial.rmdir()
    manifest["sequences"] = sorted(entries.values(), key=lambda e: e["path"])
    _write_lists(preset, root, manifest["sequences"])
    manifest["status"] = "complete"
    manifest["rendered_this_run"] = len(missing)
    manifest["render_seconds_this_run"] = round(time.perf_counter() - start, 3)
    manifest["workers"] = workers
    _write_json(manifest_path, manifest)
    return manifest
