"""The synthetic renderer's depth channel, camouflage mode and DepthTrack-layout preset (rgbd-camo-mini)."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion_adapter.data.synthetic import (
    ATTRIBUTES,
    PRESETS,
    SynthPreset,
    cli,
    get_preset,
    planned_sequences,
    render_benchmark,
    render_sequence,
    sequence_names,
)
from fusion_adapter.data.synthetic.benchmark import sequence_rng
from fusion_adapter.data.synthetic.depth import BACKGROUND_MM, TARGET_MM

CLASSES = ["GlassBall", "OpaqueBox"]
#: rgbd-camo-mini cut down for tests: 2 classes x (1 ordinary + 1 camouflaged), 5-6 frames (same stream and size).
SMALL = dataclasses.replace(get_preset("rgbd-camo-mini"), sequences_per_class=1, opaque_sequences_per_class=1,
                            camouflaged_per_class=1, min_frames=5, max_frames=6)
NAMES = {"GlassBall_1", "CamoGlassBall_1", "OpaqueBox_1", "CamoOpaqueBox_1"}

# Digests of the RGB renderer's output for existing presets (_digest below). The frames were pinned before depth and
# camouflage were added and pinned again when the renderer moved to its portable primitives (data/synthetic/
# portable.py), whose bits are the same on every CPU (tests/test_synthetic_portable.py); the preset fields have not
# changed since before depth and camouflage. A change here means existing presets render differently.
PINNED = {
    "tiny": "ea9d624ff7778f846bdf33fa421be3e421ea9ed9895870d65ad3a3aaefc4cea2",
    "totb-mini": "354195a6c0c93dc2025e7a9ef1fee0d26c049e34f1d32623490fd8e5db482558",
    "presets": "dab72aea63a9caa67d4a5789073b467bba9cd093a706e5d5c4854a2b97844fa1",
}


def _hashes(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "manifest.json"}


def _digest(preset: SynthPreset, classes: list[str]) -> str:
    h = hashlib.sha256()
    for cls in classes:
        rng = sequence_rng(preset, 0, cls, 1)
        n = int(rng.integers(preset.min_frames, preset.max_frames + 1))
        seq = render_sequence(cls, preset.width, preset.height, n, rng)
        for a in (seq.frames, seq.masks, seq.boxes, seq.full_occlusion, seq.out_of_view):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(json.dumps(seq.attributes, sort_keys=True).encode())
    return h.hexdigest()


def _ring(mask: np.ndarray, inner: int = 2, outer: int = 6) -> np.ndarray:
    def disc(r: int) -> np.ndarray:
        return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    m = mask.astype(np.uint8)
    return (cv2.dilate(m, disc(outer)) > 0) & ~(cv2.dilate(m, disc(inner)) > 0)


def _depth_ratio(depth: np.ndarray, masks: np.ndarray) -> float:
    """Median over frames of median valid depth inside the mask / median valid depth in a ring around it."""
    ratios = []
    for d, m in zip(depth, masks > 0):
        inside, around = d[m], d[_ring(m)]
        inside, around = inside[inside > 0], around[around > 0]
        if len(inside) >= 10 and len(around) >= 10:
            ratios.append(np.median(inside) / np.median(around))
    return float(np.median(ratios))


def _rgb_contrast(frames: np.ndarray, masks: np.ndarray) -> tuple[float, float]:
    """Mean over frames of (Lab colour distance target vs ring, gradient on the outline / gradient in the ring)."""
    colour, edge = [], []
    for frame, m in zip(frames, masks > 0):
        if m.sum() < 30:
            continue
        ring = _ring(m)
        lab = cv2.cvtColor(frame, cv2.COLOR_RGB2LAB).astype(np.float64)
        colour.append(np.linalg.norm(lab[m].mean(0) - lab[ring].mean(0)))
        gray = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(np.float64)
        grad = np.hypot(cv2.Sobel(gray, cv2.CV_64F, 1, 0), cv2.Sobel(gray, cv2.CV_64F, 0, 1))
        u8, k = m.astype(np.uint8), np.ones((3, 3), np.uint8)
        outline = (cv2.dilate(u8, k) > 0) & ~(cv2.erode(u8, k) > 0)
        edge.append(grad[outline].mean() / (grad[ring].mean() + 1e-6))
    return float(np.mean(colour)), float(np.mean(edge))


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("rgbd") / "small"
    render_benchmark(root, preset=SMALL, seed=0, classes=CLASSES, workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def pairs() -> dict[tuple[str, int], tuple]:
    """The same sequence (class, seed) rendered ordinary and camouflaged, both with the same depth generator."""
    out = {}
    for cls in ("GlassBall", "Beaker", "OpaqueBall", "OpaqueBox"):
        for seed in (0, 1):
            out[cls, seed] = tuple(
                render_sequence(cls, 128, 96, 10, np.random.default_rng(seed), aim=set(),
                                depth_rng=np.random.default_rng(10 + seed),
                                camouflage_rng=np.random.default_rng(20 + seed) if camo else None)
                for camo in (False, True))
    return out


def test_existing_presets_render_their_pinned_frames_on_any_cpu() -> None:
    assert _digest(get_preset("tiny"), ["GlassBall", "Bulb", "OpaqueBox"]) == PINNED["tiny"]
    mini = dataclasses.replace(get_preset("totb-mini"), min_frames=5, max_frames=5)
    assert _digest(mini, ["WineGlass", "OpaqueMug"]) == PINNED["totb-mini"]
    old = {k: get_preset(k).to_dict() for k in ["tiny", "totb-mini", "tomp-pretrain", "tomp-pretrain-mini"]}
    assert hashlib.sha256(json.dumps(old, sort_keys=True).encode()).hexdigest() == PINNED["presets"]
    assert not any(get_preset(k).extended for k in old) and get_preset("rgbd-camo-mini").extended


def test_rgbd_preset_writes_the_depthtrack_layout(small: Path) -> None:
    preset = get_preset("rgbd-camo-mini")
    assert (preset.width, preset.height, preset.layout, preset.depth, preset.mask) == (160, 120, "depthtrack",
                                                                                        True, "target")
    every = planned_sequences(preset)
    assert len(every) == 4 * len(preset.transparent_classes + preset.opaque_classes)
    assert sum(k.camouflaged for k in every) * 2 == len(every) and len(sequence_names(preset)) * 2 == len(every)
    manifest = json.loads((small / "manifest.json").read_text())
    assert manifest["format"] == "depthtrack" and manifest["status"] == "complete"
    assert {e["name"] for e in manifest["sequences"]} == NAMES
    assert {p.name for p in small.iterdir() if p.is_dir()} == NAMES
    assert (small / "list.txt").read_text().split() == sorted(NAMES)
    assert (small / "camouflage.txt").read_text().split() == ["CamoGlassBall_1", "CamoOpaqueBox_1"]
    for entry in manifest["sequences"]:
        folder, n = small / entry["path"], entry["frames"]
        camo = entry["name"].startswith("Camo")
        assert entry["camouflage"] is camo and ("camouflage_params" in entry) is camo and "depth" in entry
        assert SMALL.min_frames <= n <= SMALL.max_frames
        stems = [f"{i:08d}" for i in range(1, n + 1)]
        assert [p.stem for p in sorted((folder / "color").glob("*.jpg"))] == stems
        for sub in ("depth", "mask"):
            assert [p.stem for p in sorted((folder / sub).glob("*.png"))] == stems
        color = cv2.imread(str(folder / "color" / "00000001.jpg"))
        depth = cv2.imread(str(folder / "depth" / "00000001.png"), cv2.IMREAD_UNCHANGED)
        mask = cv2.imread(str(folder / "mask" / "00000001.png"), cv2.IMREAD_UNCHANGED)
        assert color.shape == (120, 160, 3) and depth.shape == mask.shape == (120, 160)
        assert depth.dtype == np.uint16 and mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255}
        boxes = np.loadtxt(folder / "groundtruth.txt", delimiter=",", ndmin=2)
        assert boxes.shape == (n, 4) and np.isfinite(boxes[0]).all()
        tags = {t: np.loadtxt(folder / f"{t}.tag", dtype=int, ndmin=1)
                for t in ("full-occlusion", "out-of-frame", "camouflage")}
        assert all(v.shape == (n,) for v in tags.values()) and set(tags["camouflage"]) == {int(camo)}
        absent = (tags["full-occlusion"] | tags["out-of-frame"]).astype(bool)
        assert (np.isnan(boxes).all(1) == absent).all()
        x, y, w, h = boxes[0].astype(int)
        inside = np.zeros_like(mask)
        inside[y - 1:y - 1 + h, x - 1:x - 1 + w] = 1
        assert mask.any() and not (mask * (1 - inside)).any()  # the whole target, opaque ones too
        attrs = [int(v) for v in (folder / "attributes.txt").read_text().strip().split(",")]
        assert [a for a, v in zip(ATTRIBUTES, attrs) if v] == entry["attributes"]
    assert not (small / ".partial").exists()


def test_the_depthtrack_reader_loads_the_rendered_benchmark(small: Path) -> None:
    multimodal = pytest.importorskip("fusion_adapter.data.multimodal")
    dataset = multimodal.load_depthtrack(small)
    assert {s.name for s in dataset} == NAMES
    sequence = dataset["CamoOpaqueBox_1"]
    frame = sequence.frames.read(0)
    assert frame.shape == (120, 160, 4) and multimodal.aux_channels(sequence) == 1
    assert sequence.mask(0).any()


def test_depth_is_millimetres_with_holes_at_edges_and_speckles(pairs: dict) -> None:
    seq = pairs["OpaqueBox", 0][0]
    depth = seq.depth
    assert depth.dtype == np.uint16 and depth.shape == seq.frames.shape[:3]
    valid = depth[depth > 0]
    assert 0.005 < (depth == 0).mean() < 0.2
    assert valid.min() >= 0.3 * TARGET_MM[0] and valid.max() <= 1.1 * BACKGROUND_MM[1]
    inside = [np.median(d[(m > 0) & (d > 0)]) for d, m in zip(depth, seq.target_masks) if m.any()]
    assert TARGET_MM[0] * 0.7 <= np.min(inside) and np.max(inside) <= TARGET_MM[1]
    assert np.abs(np.diff(inside)).max() < 0.15 * np.median(inside)  # the target's depth varies smoothly
    band_holes, far_holes = [], []
    for d, m in zip(depth, seq.target_masks > 0):
        u8 = m.astype(np.uint8)
        band = (cv2.dilate(u8, np.ones((5, 5), np.uint8)) > 0) & ~(cv2.erode(u8, np.ones((5, 5), np.uint8)) > 0)
        far = ~(cv2.dilate(u8, np.ones((17, 17), np.uint8)) > 0)
        band_holes.append((d[band] == 0).mean())
        far_holes.append((d[far] == 0).mean())
    assert np.mean(far_holes) > 0  # random speckles away from any edge
    assert np.mean(band_holes) > 3 * np.mean(far_holes)  # and many more at the object's depth edge
    glass = pairs["GlassBall", 0][0]
    assert (glass.depth[glass.masks > 0] == 0).mean() > 2 * (depth[seq.target_masks > 0] == 0).mean()


def test_transparent_objects_are_weakly_visible_in_depth_and_opaque_ones_strongly(pairs: dict) -> None:
    for (cls, _), (seq, camo) in pairs.items():
        glass = not cls.startswith("Opaque")
        ratio = _depth_ratio(seq.depth, seq.masks if glass else seq.target_masks)
        if glass:  # the sensor reads the scene behind the glass: about the depth around it
            assert 0.9 < ratio < 1.1, (cls, ratio)
        else:  # an opaque object stands well in front of the scene
            assert ratio < 0.7, (cls, ratio)
        assert (camo.depth == seq.depth).all()  # camouflage is an RGB matter only


def test_camouflage_lowers_the_rgb_contrast_and_changes_only_the_target(pairs: dict) -> None:
    for cls in ("GlassBall", "Beaker", "OpaqueBall", "OpaqueBox"):
        plain = np.array([_rgb_contrast(pairs[cls, s][0].frames, pairs[cls, s][0].target_masks) for s in (0, 1)])
        camo = np.array([_rgb_contrast(pairs[cls, s][1].frames, pairs[cls, s][1].target_masks) for s in (0, 1)])
        colour, edge = camo.mean(0) / plain.mean(0)
        assert edge < 0.6, (cls, edge)  # the outline all but disappears
        if cls.startswith("Opaque"):
            assert colour < 0.6, (cls, colour)  # and the body wears the background's colours
    for seq, camo in pairs.values():
        assert (seq.boxes == camo.boxes).all() and (seq.target_masks == camo.target_masks).all()
        near = np.stack([cv2.dilate(m, np.ones((5, 5), np.uint8)) > 0 for m in seq.target_masks])
        assert (seq.frames[~near] == camo.frames[~near]).all()
        assert not (seq.frames[near] == camo.frames[near]).all()
        assert "camouflage_params" in camo.info and "camouflage_params" not in seq.info


def test_depth_and_camouflage_draw_from_their_own_generators() -> None:
    plain = render_sequence("Bulb", 96, 72, 6, np.random.default_rng(3))
    both = render_sequence("Bulb", 96, 72, 6, np.random.default_rng(3), depth_rng=np.random.default_rng(4))
    again = render_sequence("Bulb", 96, 72, 6, np.random.default_rng(3), depth_rng=np.random.default_rng(4))
    other = render_sequence("Bulb", 96, 72, 6, np.random.default_rng(3), depth_rng=np.random.default_rng(5))
    assert plain.depth is None and (plain.frames == both.frames).all() and (plain.masks == both.masks).all()
    assert (both.depth == again.depth).all() and not (both.depth == other.depth).all()


def test_same_seed_same_bytes_other_seed_differs(small: Path, tmp_path: Path) -> None:
    render_benchmark(tmp_path / "again", preset=SMALL, seed=0, classes=CLASSES, workers=1, progress=False)
    render_benchmark(tmp_path / "other", preset=SMALL, seed=1, classes=["OpaqueBox"], workers=1, progress=False)
    reference = _hashes(small)
    assert _hashes(tmp_path / "again") == reference
    other = _hashes(tmp_path / "other")
    assert other["OpaqueBox_1/depth/00000001.png"] != reference["OpaqueBox_1/depth/00000001.png"]


def test_rerun_skips_complete_sequences_and_finishes_partial_ones(small: Path, tmp_path: Path) -> None:
    root = tmp_path / "resume"
    shutil.copytree(small, root)
    shutil.rmtree(root / "CamoOpaqueBox_1")
    (root / ".partial" / "CamoOpaqueBox_1" / "color").mkdir(parents=True)
    (root / "camouflage.txt").unlink()
    manifest = render_benchmark(root, preset=SMALL, seed=0, classes=CLASSES, workers=1, progress=False)
    assert manifest["rendered_this_run"] == 1 and manifest["status"] == "complete"
    assert _hashes(root) == _hashes(small) and not (root / ".partial").exists()
    assert sum(e["camouflage"] for e in manifest["sequences"]) == 2
    with pytest.raises(ValueError, match="seed 0"):
        render_benchmark(root, preset=SMALL, seed=2, classes=CLASSES, workers=1, progress=False)


def test_cli_accepts_the_preset_and_draws_depth_in_the_contact_sheet(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, small: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    assert "rgbd-camo-mini" in parser.format_help()
    monkeypatch.setitem(PRESETS, "rgbd-camo-mini", SMALL)  # the real preset takes half a minute
    sheet = tmp_path / "sheet.png"
    args = parser.parse_args(["--out", str(tmp_path / "cli"), "--preset", "rgbd-camo-mini", "--classes",
                              ",".join(CLASSES), "--workers", "1", "--contact-sheet", str(sheet)])
    assert cli.run(args) == 0
    assert "4 sequences (2 camouflaged)" in capsys.readouterr().out
    assert _hashes(tmp_path / "cli") == _hashes(small)
    image = cv2.imread(str(sheet))
    assert image is not None and image.shape[0] >= 2 * (16 + 2 * 120)  # colour above depth, 4 strips in 2 rows


def test_bad_preset_options_are_explained() -> None:
    with pytest.raises(ValueError, match="layout must be one of totb, depthtrack"):
        SynthPreset("bad", 64, 48, 1, 1, 2, 2, layout="vot")
    with pytest.raises(ValueError, match="set depth=True"):
        SynthPreset("bad", 64, 48, 1, 1, 2, 2, layout="depthtrack")
    with pytest.raises(ValueError, match="mask must be one of"):
        SynthPreset("bad", 64, 48, 1, 1, 2, 2, mask="all")
    with pytest.raises(ValueError, match="camouflaged_per_class"):
        SynthPreset("bad", 64, 48, 1, 1, 2, 2, camouflaged_per_class=-1)
