"""The synthetic TOTB-style renderer: layout, annotations, determinism, resuming, attributes, CLI."""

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
    OPAQUE_CLASSES,
    TRANSPARENT_CLASSES,
    SynthPreset,
    cli,
    contact_sheet,
    get_preset,
    render_benchmark,
    render_sequence,
)
from fusion_adapter.data.synthetic.scene import measure

SUBSET = ["GlassBall", "WineGlass", "OpaqueBall"]


def _hashes(root: Path, classes: list[str] | None = None) -> dict[str, str]:
    out = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        if path.is_file() and path.name != "manifest.json" and (classes is None or rel.split("/")[0] in classes):
            out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def _flags(path: Path) -> np.ndarray:
    return np.array([int(x) for x in path.read_text().strip().split(",")])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "tiny"
    render_benchmark(root, preset="tiny", seed=0, workers=1, progress=False)
    return root


def test_tiny_preset_writes_totb_layout(tiny: Path) -> None:
    preset = get_preset("tiny")
    manifest = json.loads((tiny / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["seed"] == 0
    assert manifest["preset"]["name"] == "tiny" and manifest["attributes_order"] == list(ATTRIBUTES)
    classes = {e["class"] for e in manifest["sequences"]}
    assert classes == set(TRANSPARENT_CLASSES) | set(preset.opaque_classes)
    assert len(TRANSPARENT_CLASSES) == 15 and not set(OPAQUE_CLASSES) & set(TRANSPARENT_CLASSES)
    for entry in manifest["sequences"]:
        folder = tiny / entry["path"]
        assert folder == tiny / entry["class"] / f"{entry['class']}_1"
        frames = sorted((folder / "img").glob("*.jpg"))
        n = entry["frames"]
        assert [f.name for f in frames] == [f"{i:05d}.jpg" for i in range(1, n + 1)]
        assert preset.min_frames <= n <= preset.max_frames
        image = cv2.imread(str(frames[0]))
        assert image.shape == (preset.height, preset.width, 3)
        boxes = np.loadtxt(folder / "groundtruth.txt", delimiter=",", ndmin=2)
        assert boxes.shape == (n, 4) and (boxes[:, 2:] > 0).all() and (boxes[:, :2] >= 1).all()
        assert boxes[0, 0] + boxes[0, 2] - 1 <= preset.width and boxes[0, 1] + boxes[0, 3] - 1 <= preset.height
        foc, ov = _flags(folder / "full_occlusion.txt"), _flags(folder / "out_of_view.txt")
        assert foc.shape == ov.shape == (n,) and set(foc) | set(ov) <= {0, 1}
        attrs = _flags(folder / "attributes.txt")
        assert attrs.shape == (12,) and [a for a, v in zip(ATTRIBUTES, attrs) if v] == entry["attributes"]
        assert attrs[ATTRIBUTES.index("FOC")] == foc.any() and attrs[ATTRIBUTES.index("OV")] == ov.any()
        masks = [cv2.imread(str(folder / "mask" / f"{i:05d}.png"), cv2.IMREAD_UNCHANGED) for i in range(1, n + 1)]
        assert all(m.dtype == np.uint8 and m.shape == image.shape[:2] and set(np.unique(m)) <= {0, 255}
                   for m in masks)
        if entry["kind"] == "opaque":
            assert all(not m.any() for m in masks)
        else:
            x, y, w, h = boxes[0].astype(int)
            inside = np.zeros_like(masks[0])
            inside[y - 1:y - 1 + h, x - 1:x - 1 + w] = 1
            assert masks[0].any() and not (masks[0] * (1 - inside)).any()
    assert not (tiny / ".partial").exists()


def test_same_seed_same_bytes_other_seed_differs(tiny: Path, tmp_path: Path) -> None:
    again, other = tmp_path / "again", tmp_path / "other"
    render_benchmark(again, preset="tiny", seed=0, classes=SUBSET, workers=1, progress=False)
    render_benchmark(other, preset="tiny", seed=1, classes=SUBSET, workers=1, progress=False)
    reference = _hashes(tiny, SUBSET)
    assert reference and _hashes(again) == reference
    different = _hashes(other)
    assert set(different) != set(reference) or all(different[k] != reference[k] for k in reference if "img/" in k)


def test_a_preset_sharing_a_stream_holds_the_first_sequences_of_the_larger_one(tmp_path: Path) -> None:
    # tomp-pretrain-mini must be exactly the first sequences tomp_tiny was pretrained on (docs/results.md).
    mini, full = get_preset("tomp-pretrain-mini"), get_preset("tomp-pretrain")
    assert mini.stream == full.stream == "tomp-pretrain"
    assert mini.opaque_sequences_per_class < full.opaque_sequences_per_class
    small = {"width": 64, "height": 48, "min_frames": 2, "max_frames": 2}
    two = dataclasses.replace(full, opaque_sequences_per_class=2, **small)
    one = dataclasses.replace(mini, opaque_sequences_per_class=1, **small)
    unrelated = dataclasses.replace(one, stream="")   # defaults to its own name: another stream
    for preset, folder in ((two, "two"), (one, "one"), (unrelated, "unrelated")):
        render_benchmark(tmp_path / folder, preset=preset, classes=["OpaqueBall"], workers=1, progress=False)
    first = _hashes(tmp_path / "one")
    assert first and first.items() <= _hashes(tmp_path / "two").items()
    assert _hashes(tmp_path / "unrelated") != first


def test_rerun_skips_complete_sequences_and_finishes_partial_ones(tmp_path: Path) -> None:
    root = tmp_path / "resume"
    render_benchmark(root, preset="tiny", seed=3, classes=SUBSET, workers=1, progress=False)
    before = _hashes(root)
    shutil.rmtree(root / "WineGlass" / "WineGlass_1")
    (root / ".partial" / "WineGlass_1" / "img").mkdir(parents=True)
    manifest = render_benchmark(root, preset="tiny", seed=3, classes=SUBSET, workers=1, progress=False)
    assert manifest["rendered_this_run"] == 1 and manifest["status"] == "complete"
    assert _hashes(root) == before and not (root / ".partial").exists()
    with pytest.raises(ValueError, match="seed 3"):
        render_benchmark(root, preset="tiny", seed=4, workers=1, progress=False)


def test_synth_never_renders_into_a_folder_that_is_not_its_own(tmp_path: Path, capsys) -> None:
    """Regression: `synth --out <a real DepthTrack copy>` adopted folders named like synthetic sequences and rewrote
    the dataset's list.txt, so the user's own sequence no longer loaded."""
    from fusion_adapter.cli import main

    dataset = tmp_path / "DepthTrack"
    (dataset / "Cup_1" / "color").mkdir(parents=True)
    (dataset / "list.txt").write_text("Cup_1\n")
    before = _hashes(dataset)
    assert main(["synth", "--out", str(dataset), "--preset", "rgbd-camo-tiny"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "is no synthetic render" in err and "list.txt" in err
    assert _hashes(dataset) == before and (dataset / "list.txt").read_text() == "Cup_1\n"


def test_a_damaged_manifest_is_named_with_the_fix(tmp_path: Path, capsys) -> None:
    """Regression: a damaged manifest.json of a render folder ended synth in a JSONDecodeError or AttributeError."""
    from fusion_adapter.cli import main

    out = tmp_path / "synth"
    out.mkdir()
    for damage in ("{not json", "[1]", '{"preset": 3}', '{"sequences": {}}', b"\xff\xfe"):
        path = out / "manifest.json"
        path.write_bytes(damage) if isinstance(damage, bytes) else path.write_text(damage)
        assert main(["synth", "--out", str(out), "--preset", "tiny"]) == 1
        err = capsys.readouterr().err
        assert err.startswith(f"error: {path} is damaged") and "render again" in err, (damage, err)


def test_unknown_names_are_explained() -> None:
    with pytest.raises(ValueError, match="known presets: tiny, totb-mini"):
        get_preset("totb-huge")
    with pytest.raises(ValueError, match="not in preset"):
        render_benchmark("/nonexistent-never-written", preset="tiny", classes=["Teapot"])
    with pytest.raises(ValueError, match="unknown attributes"):
        render_sequence("Beaker", 96, 72, 4, np.random.default_rng(0), aim={"XYZ"})
    with pytest.raises(ValueError, match="frames must be at least"):
        SynthPreset("bad", 8, 8, 1, 1, 1, 1)


@pytest.mark.parametrize(("cls", "aim"), [("Beaker", {"FOC"}), ("GlassBall", {"OV"}), ("OpaqueBox", set())])
def test_staged_occlusion_and_out_of_view_are_flagged(cls: str, aim: set[str]) -> None:
    seq = render_sequence(cls, 128, 96, 30, np.random.default_rng(7), aim=aim)
    assert seq.frames.shape == (30, 96, 128, 3) and seq.masks.shape == (30, 96, 128)
    assert seq.full_occlusion.any() == ("FOC" in aim) == seq.attributes["FOC"]
    assert seq.out_of_view.any() == ("OV" in aim) == seq.attributes["OV"]
    assert not seq.full_occlusion[0] and not seq.out_of_view[0]
    hidden = seq.full_occlusion | seq.out_of_view
    if hidden.any():
        assert (seq.boxes[hidden, 2:] > 0).all()
        if cls != "OpaqueBox":
            assert seq.masks[seq.full_occlusion].sum() <= 0.05 * seq.masks[0].sum() * seq.full_occlusion.sum()


def test_attribute_rules_follow_the_boxes() -> None:
    n = 10
    boxes = np.tile([10.0, 10.0, 40.0, 40.0], (n, 1))
    quiet = dict(gain_ratio=1.0, deform=0.0, blur_max=1.0, rotation_degrees=0.0, clutter=0.0,
                 lookalike_near_fraction=0.0)
    zeros, no = np.zeros(n), np.zeros(n, dtype=bool)
    labels, _ = measure(boxes, ~no, zeros, no, no, 640, 480, quiet)
    assert not any(labels.values())
    grown = boxes.copy()
    grown[5:, 2:] = 60  # area x2.25 -> SV
    grown[8, 0] = 50  # centre jumps 40 px > 50% of 60 -> FM
    labels, _ = measure(grown, ~no, zeros, no, no, 640, 480, quiet)
    assert labels["SV"] and labels["FM"] and not labels["ARC"] and not labels["LR"]
    wide = boxes.copy()
    wide[4:, 2] = 90  # aspect x2.25 -> ARC
    labels, _ = measure(wide, ~no, zeros, no, no, 200, 200, quiet)
    assert labels["ARC"] and not labels["LR"]
    small = np.tile([10.0, 10.0, 5.0, 5.0], (n, 1))  # 25 px < 1000 px at 640x480 -> LR
    occ = zeros.copy()
    occ[3] = 0.5
    loud = dict(quiet, gain_ratio=1.8, deform=0.1, blur_max=25.0, rotation_degrees=90.0, clutter=1.0)
    labels, _ = measure(small, ~no, occ, no, no, 640, 480, loud)
    assert all(labels[a] for a in ("LR", "POC", "IV", "DEF", "MB", "ROT", "BC"))


def test_cli_renders_in_parallel_identically_and_draws_a_contact_sheet(
        tiny: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    sheet = tmp_path / "sheet.png"
    args = parser.parse_args(["--out", str(tmp_path / "b"), "--preset", "tiny", "--classes", "Bulb,OpaqueBox",
                              "--workers", "2", "--contact-sheet", str(sheet)])
    assert cli.run(args) == 0
    assert _hashes(tmp_path / "b") == _hashes(tiny, ["Bulb", "OpaqueBox"])
    image = cv2.imread(str(sheet))
    assert image is not None and image.shape[1] >= 2 * 96
    assert "2 sequences" in capsys.readouterr().out
    from fusion_adapter.cli import main

    assert main(["synth", "--out", str(tmp_path / "c"), "--preset", "nope"]) == 1  # the one error path: error:, 1
    assert capsys.readouterr().err.startswith("error: unknown synthetic preset 'nope'; known presets")
    with pytest.raises(FileNotFoundError, match="no sequences"):
        contact_sheet(tmp_path / "empty-dir", tmp_path / "x.png")


def test_a_script_without_a_main_guard_gets_told_how_to_render_in_parallel(tmp_path):
    """Regression: workers are spawned and import the calling script again; without `if __name__ == "__main__":`
    they died at start and the caller saw a bare BrokenProcessPool."""
    import os
    import subprocess
    import sys

    script = tmp_path / "render.py"
    script.write_text(
        "from fusion_adapter.data.synthetic import render_benchmark\n"
        f"render_benchmark({str(tmp_path / 'out')!r}, preset='tiny', classes=['Beaker', 'Bulb'], workers=2,"
        " progress=False)\n"
    )
    src = Path(__file__).resolve().parents[1] / "src"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(src), os.environ.get("PYTHONPATH")) if p)}
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode != 0
    assert 'if __name__ == "__main__":' in done.stderr and "workers=1" in done.stderr
