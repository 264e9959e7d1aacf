"""The synthetic RGB-T benchmark (rgbt-tiny / rgbt-mini): LasHeR's layout, a warm target in 16-bit infrared, the
RGB-to-infrared offset in each sequence's metadata, and low-light, camouflaged and ordinary sequences."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import fusion_adapter as fa
from fusion_adapter.data.multimodal import register
from fusion_adapter.data.synthetic import SynthPreset, get_preset, planned_sequences, render_benchmark, render_sequence
from fusion_adapter.data.synthetic.thermal import OFFSET_FRACTION, counts

CONDITIONS = {"GlassBall_1": "ordinary", "OpaqueBox_1": "ordinary", "CamoGlassBall_1": "camouflaged",
              "CamoOpaqueBox_1": "camouflaged", "LowLightGlassBall_1": "low-light", "LowLightOpaqueBox_1": "low-light"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("rgbt") / "rgbt-tiny"
    render_benchmark(root, preset="rgbt-tiny", seed=0, workers=1, progress=False)
    return root


def test_rgbt_tiny_is_written_in_lashers_layout_and_load_lasher_reads_it(tiny: Path) -> None:
    manifest = json.loads((tiny / "manifest.json").read_text())
    assert manifest["format"] == "lasher" and manifest["status"] == "complete"
    assert {e["name"]: e["condition"] for e in manifest["sequences"]} == CONDITIONS
    assert (tiny / "list.txt").read_text().split() == sorted(CONDITIONS)
    assert (tiny / "low_light.txt").read_text().split() == ["LowLightGlassBall_1", "LowLightOpaqueBox_1"]
    assert (tiny / "camouflage.txt").read_text().split() == ["CamoGlassBall_1", "CamoOpaqueBox_1"]
    folder = tiny / "GlassBall_1"
    entry = next(e for e in manifest["sequences"] if e["name"] == "GlassBall_1")
    assert (folder / "visible" / "v000000.jpg").is_file() and (folder / "mask" / "000000.png").is_file()
    raw = cv2.imread(str(folder / "infrared" / "i000000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (72, 96) and raw.min() > counts(np.array(0.0))  # above 0 C
    ds = fa.data.load_lasher(tiny)
    assert ds.names == sorted(CONDITIONS) and not ds.skipped
    seq = ds["GlassBall_1"]
    assert len(seq) == entry["frames"] and seq.frame(0).shape == (72, 96, 4) and seq.mask_paths is not None
    assert seq.meta["aux"] == {"modality": "thermal", "channels": 1, "preprocessing": {"form": "gray", "range": None},
                               "bit_depth": 16, "offset_px": entry["thermal"]["offset_px"]}
    assert [s.name for s in fa.data.apply_split(ds, "names:LowLight*")] == ["LowLightGlassBall_1",
                                                                            "LowLightOpaqueBox_1"]
    assert len(fa.data.apply_split(ds, "names:!LowLight*,!Camo*")) == 2


def test_the_offset_is_small_in_the_metadata_and_registering_by_it_aligns_the_warm_target(tiny: Path) -> None:
    limit = max(1, round(OFFSET_FRACTION * 96))
    ds = fa.data.load_lasher(tiny)
    assert any(seq.meta["aux"]["offset_px"] != [0, 0] for seq in ds)
    for seq in ds:
        dx, dy = seq.meta["aux"]["offset_px"]
        assert max(abs(dx), abs(dy)) <= limit
        assert (seq.path / "infrared_offset.txt").read_text().strip() == f"{dx},{dy}"
        registered, raw, inside = [], [], []
        for i in range(len(seq)):
            mask = cv2.imread(str(seq.mask_paths[i]), cv2.IMREAD_GRAYSCALE) > 0
            if mask.sum() < 20:
                continue
            ir = seq.frame(i)[..., 3].astype(float)  # registered by the reader
            unregistered = register(ir, (-dx, -dy))  # as the infrared camera recorded it
            inside.append(ir[mask].mean() > ir[~mask].mean() + 40)  # the target is warm
            registered.append(np.corrcoef(ir.ravel(), mask.ravel())[0, 1])
            raw.append(np.corrcoef(unregistered.ravel(), mask.ravel())[0, 1])
        assert np.mean(inside) > 0.8, seq.name
        if (dx, dy) != (0, 0):
            assert np.mean(registered) > np.mean(raw), seq.name  # the mask lies on the registered target


def test_low_light_darkens_only_the_colour_frames_and_every_extra_draws_from_its_own_generator() -> None:
    def render(**extras):
        return render_sequence("OpaqueMug", 96, 72, 6, np.random.default_rng(3), aim=set(), **extras)

    plain = render()
    thermal = render(thermal_rng=np.random.default_rng(1))
    night = render(thermal_rng=np.random.default_rng(1), low_light_rng=np.random.default_rng(2))
    np.testing.assert_array_equal(plain.frames, thermal.frames)  # infrared leaves the colour frames alone
    np.testing.assert_array_equal(thermal.infrared, night.infrared)  # low light leaves the infrared alone
    for name in ("boxes", "masks", "target_masks"):
        np.testing.assert_array_equal(getattr(plain, name), getattr(night, name))
    assert plain.infrared is None and night.infrared.dtype == np.uint16
    assert night.frames.mean() < 0.45 * plain.frames.mean() and "low_light" in night.info
    assert set(night.info["thermal"]) >= {"ambient_c", "target_c", "warm_distractors", "halo", "offset_px"}


def test_the_target_is_warmer_than_the_scene_and_some_sequences_have_warm_distractors() -> None:
    warm_distractors = []
    for seed in range(10):
        seq = render_sequence("GlassBall", 96, 72, 4, np.random.default_rng(seed), aim={"BC"},
                              thermal_rng=np.random.default_rng(100 + seed))
        info = seq.info["thermal"]
        assert info["target_c"] > info["ambient_c"] + 7
        warm = [o for o in info["objects"] if o["role"] == "distractor" and o["celsius"] > info["target_c"] - 3.5]
        warm_distractors.append(bool(warm))
        assert not warm or info["warm_distractors"]
    assert any(warm_distractors) and not all(warm_distractors)


def test_rgbt_presets_and_their_options() -> None:
    mini = get_preset("rgbt-mini")
    keys = planned_sequences(mini)
    assert len(keys) == 84 and (mini.width, mini.height) == (160, 120) and mini.thermal and mini.layout == "lasher"
    assert {k.condition for k in keys} == {"ordinary", "camouflaged", "low-light"}
    assert sum(k.low_light for k in keys) == sum(k.camouflaged for k in keys) == 28
    assert mini.to_dict()["low_light_per_class"] == 2 and "low_light_per_class" not in get_preset("tiny").to_dict()
    for bad in ({"layout": "lasher"}, {"thermal": True}, {"thermal": True, "depth": True, "layout": "lasher"}):
        with pytest.raises(fa.FusionAdapterError, match="infrared frames are written in the lasher layout"):
            SynthPreset("bad", 64, 48, 1, 1, 2, 2, **bad)
    with pytest.raises(fa.FusionAdapterError, match="low_light_per_class must be 0 or more"):
        dataclasses.replace(mini, low_light_per_class=-1)
