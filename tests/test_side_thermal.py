"""thermal_tiny: the infrared side branch (aux input, one channel, sensor "thermal") and its bundled weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open

import fusion_adapter as fa
from fusion_adapter.data.synthetic import render_benchmark
from fusion_adapter.side import FeatureInfo, run_sides
from fusion_adapter.side.thermal import ThermalResNetBranch
from fusion_adapter.weights import bundled_weights


def test_thermal_tiny_reads_one_infrared_aux_channel_and_says_which_sensor() -> None:
    assert "thermal_tiny" in fa.side_branches.list("thermal*")
    branch = fa.side_branches.create("thermal_tiny")
    assert isinstance(branch, ThermalResNetBranch) and branch.aux_modality == "thermal"
    assert fa.side_branches.create("depth_tiny").aux_modality == "depth"
    assert branch.side_input == "aux" and branch.aux_channels == 1
    assert branch.feature_info == [FeatureInfo(64, 16, "layer3")]
    assert not any(p.requires_grad for p in branch.parameters())  # frozen, as every built-in branch
    maps = run_sides([branch], torch.rand(2, 3, 64, 96), torch.rand(2, 1, 64, 96))
    assert [tuple(m.shape) for m in maps] == [(2, 64, 4, 6)]
    with pytest.raises(fa.FusionAdapterError, match="either pretrained=True or checkpoint"):
        fa.side_branches.create("thermal_tiny", pretrained=True, checkpoint="x.safetensors")


def test_the_bundled_weights_load_strictly_and_record_how_they_were_trained() -> None:
    branch = fa.side_branches.create("thermal_tiny", pretrained=True)
    assert branch.load_report.ok and not branch.load_report.missing
    fresh = fa.side_branches.create("thermal_tiny")
    assert not torch.equal(branch.backbone.conv1.weight, fresh.backbone.conv1.weight)
    path = bundled_weights("thermal_tiny")
    assert path.stat().st_size < 2**20
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    assert meta["branch"] == "thermal_tiny" and "--branch thermal_tiny" in meta["command"]
    assert json.loads(meta["thermal_preprocessing"]) == {"form": "gray", "range": None}
    assert json.loads(meta["result"])["miou"] > 0.6


def test_a_fused_tracker_feeds_thermal_tiny_the_infrared_of_a_synthetic_rgbt_sequence(tmp_path) -> None:
    root = tmp_path / "rgbt"
    render_benchmark(root, preset="rgbt-tiny", seed=0, classes=["OpaqueBox"], workers=1, progress=False)
    seq = fa.data.load_lasher(root, split="names:LowLight*")["LowLightOpaqueBox_1"]
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    thermal = fa.side_branches.create("thermal_tiny", pretrained=True)
    fused = fa.attach(net, fa.FeatureFusionAdapter.for_tracker("tomp_tiny", thermal), thermal, tracker="tomp_tiny")
    seen = []
    handle = thermal.register_forward_pre_hook(lambda module, args: seen.append(args[0].detach().clone()))
    try:
        tracker = fused.online_tracker()
        tracker.initialize(seq.frame(0), seq.init_box)
        box, _ = tracker.track(seq.frame(1))
    finally:
        handle.remove()
        fused.detach()
    assert np.isfinite(np.asarray(box, dtype=float)).all() and seen and seen[-1].shape[1] == 1
