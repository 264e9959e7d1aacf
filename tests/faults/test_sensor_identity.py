"""Sensor identity: depth and thermal are told apart, and so are two preparations of one sensor.

Regressions of issue 25, items 1 and 2: a depth adapter tracked LasHeR's infrared (or was served `ir` over TraX)
without a word, a `kind = "lasher"` recipe trained depth_tiny on thermal frames, and a JET depth recipe trained the
one-channel depth_tiny on the JET map's first channel. Only channel counts were compared.
"""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.cli import main
from fusion_adapter.data.processing import TripletDataset
from fusion_adapter.data.sequence import FrameReadError
from fusion_adapter.integrations.vot import check_tracker_channels
from fusion_adapter.sensor import SensorMismatchError, check_sensor, sensor_mismatch
from fusion_adapter.train import RecipeError, TwoStepTrainer, build_fused, recipe_from_dict
from tests.test_second_sensor import _write_depthtrack


def _write_lasher(root, name: str = "walker", frames: int = 4):
    """A LasHeR-layout sequence: visible JPEGs and 8-bit infrared JPEGs."""
    folder = root / name
    (folder / "visible").mkdir(parents=True)
    (folder / "infrared").mkdir()
    rng = np.random.default_rng(2)
    for i in range(frames):
        cv2.imwrite(str(folder / "visible" / f"v{i:06d}.jpg"), rng.integers(0, 256, (72, 96, 3), dtype=np.uint8))
        cv2.imwrite(str(folder / "infrared" / f"i{i:06d}.jpg"), np.full((72, 96), 60 + 40 * i, np.uint8))
    (folder / "init.txt").write_text("".join(f"30,{20 + i},30,24\n" for i in range(frames)))
    return root


def _depth_fused():
    torch.manual_seed(0)
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    side = fa.side_branches.create("depth_tiny", pretrained=True)
    return fa.attach(net, fa.FeatureFusionAdapter.for_tracker("tomp_tiny", side, d_model=16, num_layers=1, nhead=2,
                                                              dim_feedforward=32, projection_dim=32), side,
                     tracker="tomp_tiny")  # fmt: skip


def test_records_compare_modality_channels_and_preparation():
    depth = {"modality": "depth", "channels": 1, "preprocessing": {"form": "gray", "clip_mm": None}}
    assert sensor_mismatch(depth, dict(depth)) is None
    assert sensor_mismatch({"modality": "depth", "channels": 1}, depth) is None  # only what is expected counts
    assert "modality 'thermal' where 'depth' is expected" in sensor_mismatch(depth, {**depth, "modality": "thermal"})
    assert "preprocessing" in sensor_mismatch(depth, {**depth, "preprocessing": {"form": "gray", "clip_mm": 5000.0}})
    assert "RGB only where depth, 1 channel" in sensor_mismatch(depth, None)
    with pytest.raises(SensorMismatchError, match=r"sequence x: .* the fix"):
        check_sensor(depth, {**depth, "channels": 3}, "sequence x", "the fix")


def test_a_depth_adapter_refuses_infrared_sequences_unless_told_to_track_them(tmp_path):
    fused = _depth_fused()
    assert fused.sensor == {"channels": 1, "modality": "depth"}  # what the branch declares
    thermal = fa.data.load_lasher(_write_lasher(tmp_path / "lasher"))
    with pytest.raises(SensorMismatchError, match=r"sequence walker: modality 'thermal' where 'depth'.*"
                                                  r"--allow-sensor-mismatch"):
        fa.eval.run_tracker(fused.online_tracker(), list(thermal), tmp_path / "refused", progress=False)
    assert not (tmp_path / "refused" / "walker.txt").exists()
    tracker = fused.online_tracker()
    tracker.sensor = None  # the explicit override: a depth branch on infrared, meant
    fa.eval.run_tracker(tracker, list(thermal), tmp_path / "meant", progress=False)
    assert (tmp_path / "meant" / "walker.txt").is_file()
    depth = fa.data.load_depthtrack(_write_depthtrack(tmp_path / "rgbd"))
    fa.eval.run_tracker(fused.online_tracker(), list(depth), tmp_path / "depth", progress=False)


def test_a_trained_adapter_records_its_sensor_and_tracking_checks_the_preparation(tmp_path, capsys):
    root = _write_depthtrack(tmp_path / "rgbd", frames=6)
    recipe = recipe_from_dict({
        "name": "depth-test", "seed": 1,
        "tracker": {"name": "tomp_tiny", "options": {"pretrained": True}},
        "side": {"name": "depth_tiny", "options": {"pretrained": True}},
        "adapter": {"d_model": 16, "num_layers": 1, "nhead": 2, "dim_feedforward": 32, "projection_dim": 32},
        "data": {"max_gap": 4, "num_workers": 0, "datasets": [{"name": "synthetic", "kind": "depthtrack"}]},
        "steps": [{"name": "fused", "epochs": 1, "samples_per_epoch": 2, "batch_size": 2}],
    }, {"synthetic": str(root)})  # fmt: skip
    result = TwoStepTrainer(build_fused(recipe), recipe, out_dir=tmp_path / "run", progress=False).fit()
    sensor = json.loads((result.adapter_dir / "adapter.json").read_text())["sensor"]
    assert (sensor["modality"], sensor["channels"], sensor["preprocessing"]["form"]) == ("depth", 1, "gray")
    common = ["track", "--adapter", str(result.adapter_dir), "--pretrained", "--dataset", "depthtrack",
              "--dataset-root", str(root)]  # fmt: skip
    assert main([*common, "--out", str(tmp_path / "same")]) == 0
    clipped = fa.data.load_depthtrack(root, depth={"clip_mm": 2500})  # one channel too, prepared otherwise
    tracker = fa.load_fused(result.adapter_dir, pretrained=True).online_tracker()
    with pytest.raises(SensorMismatchError, match="preprocessing"):
        fa.eval.run_tracker(tracker, list(clipped), tmp_path / "clipped", progress=False)
    assert main([*common, "--depth-form", "jet", "--out", str(tmp_path / "jet")]) == 1  # 3 channels for 1
    assert "read 1 aux channel" in capsys.readouterr().err


def _recipe(root, kind: str, **dataset_options) -> dict:
    return {
        "name": "sensor-test",
        "tracker": {"name": "tomp_tiny", "options": {"pretrained": True}},
        "side": {"name": "depth_tiny", "options": {"pretrained": True}},
        "adapter": {"d_model": 16, "num_layers": 1, "nhead": 2, "dim_feedforward": 32, "projection_dim": 32},
        "data": {"max_gap": 4, "num_workers": 0,
                 "datasets": [{"name": "synthetic", "kind": kind, "options": dataset_options}]},
        "steps": [{"name": "fused", "epochs": 1, "samples_per_epoch": 2, "batch_size": 2}],
    }  # fmt: skip


def test_track_and_vot_prepare_the_frames_as_the_adapter_was_trained(tmp_path, capsys):
    """Regression: an adapter trained on depth clipped at 2500 mm could not be tracked from the command line at its
    own preparation (the commands offered only --depth-form, and the readers' default clip was refused)."""
    from fusion_adapter.eval.cli import load_dataset_from_args
    from fusion_adapter.eval.track_cli import add_arguments
    from fusion_adapter.sensor import preparation

    root = _write_depthtrack(tmp_path / "rgbd", frames=6)
    recipe = recipe_from_dict(_recipe(root, "depthtrack", depth={"clip_mm": 2500}), {"synthetic": str(root)})
    result = TwoStepTrainer(build_fused(recipe), recipe, out_dir=tmp_path / "run", progress=False).fit()
    sensor = fa.load_fused(result.adapter_dir, pretrained=True).sensor
    assert sensor["preprocessing"]["clip_mm"] == 2500
    common = ["track", "--adapter", str(result.adapter_dir), "--pretrained", "--dataset", "depthtrack",
              "--dataset-root", str(root), "--quiet"]  # fmt: skip
    assert main([*common, "--out", str(tmp_path / "tracked")]) == 0
    assert json.loads(next((tmp_path / "tracked").glob("*_record.json")).read_text())["aux"]["preprocessing"][
        "clip_mm"] == 2500  # fmt: skip
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args([*common[1:], "--depth-form", "jet", "--out", str(tmp_path / "x")])
    jet = load_dataset_from_args(args, sensor=sensor)[0].meta["aux"]["preprocessing"]
    assert (jet["form"], jet["clip_mm"]) == ("jet", 2500)  # the form option replaces the form alone
    assert preparation(sensor, "thermal", None) == {} and preparation(None, "depth", "gray") == {"form": "gray"}


def test_the_trainer_refuses_data_of_another_sensor_or_more_channels_than_the_branch_reads(tmp_path):
    lasher = _write_lasher(tmp_path / "lasher")
    recipe = recipe_from_dict(_recipe(lasher, "lasher"), {"synthetic": str(lasher)})
    with pytest.raises(RecipeError, match=r"training data \(synthetic\): modality 'thermal' where 'depth'.*"
                                          r"allow_sensor_mismatch = true"):
        TwoStepTrainer(build_fused(recipe), recipe, out_dir=tmp_path / "thermal", progress=False)
    meant = recipe_from_dict({**_recipe(lasher, "lasher"), "allow_sensor_mismatch": True}, {"synthetic": str(lasher)})
    trainer = TwoStepTrainer(build_fused(meant), meant, out_dir=tmp_path / "meant", progress=False)
    assert trainer.fused.sensor["modality"] == "thermal"  # recorded as trained, so tracking checks against it
    rgbd = _write_depthtrack(tmp_path / "rgbd")
    jet = recipe_from_dict(_recipe(rgbd, "depthtrack", depth={"form": "jet"}), {"synthetic": str(rgbd)})
    with pytest.raises(RecipeError, match=r"channels 3 where 1 is expected.*depth form 'gray'"):
        TwoStepTrainer(build_fused(jet), jet, out_dir=tmp_path / "jet", progress=False)


def test_training_crops_never_keep_part_of_the_aux_channels(tmp_path):
    """The crop pipeline's own guard: a JET (3-channel) frame for a 1-channel branch is refused, not cut."""
    dataset = fa.data.load_depthtrack(_write_depthtrack(tmp_path / "rgbd"), depth={"form": "jet"})
    frames = TripletDataset.__new__(TripletDataset)
    frames.aux_channels = 1
    with pytest.raises(FrameReadError, match="carries 3 aux channel.*side branches read 1"):
        frames._channels(dataset[0].frame(0), "Cup_1", 0)
    frames.aux_channels = 0  # an RGB branch on RGB-D data takes the RGB part
    assert frames._channels(dataset[0].frame(0), "Cup_1", 0).shape[2] == 3


def test_a_trax_session_serves_the_adapters_sensor_only(tmp_path, capsys):
    from fusion_adapter.data.multimodal import DepthPreprocessing, ThermalPreprocessing

    tracker = _depth_fused().online_tracker()
    check_tracker_channels(tracker, ["color", "depth"], DepthPreprocessing())
    with pytest.raises(SensorMismatchError, match="TraX session's ir channel: modality 'thermal' where 'depth'"):
        check_tracker_channels(tracker, ["color", "ir"], ThermalPreprocessing())
    tracker.sensor = None  # --allow-sensor-mismatch
    check_tracker_channels(tracker, ["color", "ir"], ThermalPreprocessing())
    with pytest.raises(SystemExit):
        main(["vot", "--adapter", str(tmp_path), "--channels", "color,ir", "--depth-form", "jet"])
    assert "--depth-form prepares the depth channel; pass --channels color,depth" in capsys.readouterr().err
