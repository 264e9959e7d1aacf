"""Depth side branches (depth_resnet18/50, depth_tiny), camouflage_tiny and train-side on RGB-D data."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from safetensors import safe_open

import fusion_adapter as fa
from fusion_adapter.cli import main
from fusion_adapter.errors import ContractError, FusionAdapterError
from fusion_adapter.nn.resnet import resnet18
from fusion_adapter.side import AUX_SCALE, FeatureInfo, load_depth_branch, load_depth_resnet_weights, run_sides
from fusion_adapter.side.depth import GREY_MEAN, GREY_STD, DepthResNetBranch
from fusion_adapter.side.training import BRANCHES, SideTrainConfig, find_mask_sequences, load_frames


def _tiny_torchvision_resnet(seed: int = 0) -> torch.nn.Module:
    """A torchvision-layout ResNet of depth_tiny's sizes (3-channel conv1, layer4 and fc included)."""
    torch.manual_seed(seed)
    net = resnet18(base_width=16, layers=(1, 1, 1, 1), num_classes=10).eval()
    for module in net.modules():  # non-trivial BatchNorm statistics, so a wrong load shows
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.1, 0.1)
            module.running_var.uniform_(0.5, 1.5)
    return net


def _write_rgbd(root, sequences: int = 4, frames: int = 3, size: int = 48) -> None:
    """DepthTrack-layout sequences: camouflaged RGB, a target 1 m in front of a 3 m plane, holes, masks."""
    rng = np.random.default_rng(0)
    for s in range(sequences):
        seq = root / (f"camo_{s}" if s % 2 else f"plain_{s}")
        for folder in ("color", "depth", "mask"):
            (seq / folder).mkdir(parents=True)
        for f in range(frames):
            rgb = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
            mask = np.zeros((size, size), np.uint8)
            y, x = rng.integers(4, size // 2, 2)
            mask[y : y + size // 3, x : x + size // 3] = 255
            depth = np.where(mask > 0, 1000, 3000) + rng.integers(-20, 20, (size, size))
            depth[rng.random((size, size)) < 0.05] = 0
            name = f"{f + 1:08d}"
            cv2.imwrite(str(seq / "color" / f"{name}.jpg"), rgb)
            cv2.imwrite(str(seq / "depth" / f"{name}.png"), depth.astype(np.uint16))
            cv2.imwrite(str(seq / "mask" / f"{name}.png"), mask)
        (seq / "groundtruth.txt").write_text("1,1,10,10\n" * frames)


def test_registered_branches_declare_aux_input_and_stride16_features() -> None:
    assert {"camouflage_tiny", "depth_resnet18", "depth_resnet50", "depth_tiny"} <= set(fa.side_branches.list())
    for name, channels in (("depth_resnet18", 256), ("depth_resnet50", 1024), ("depth_tiny", 64)):
        side = fa.side_branches.create(name)
        assert side.feature_info == [FeatureInfo(channels, 16, "layer3")]
        assert (side.side_input, side.aux_channels, side.input_channels) == ("aux", 1, 1)
        assert side.frozen and not any(k.startswith(("backbone.layer4", "backbone.fc")) for k in side.state_dict())
        assert side(torch.rand(2, 1, 64, 48)).shape == (2, channels, 4, 3)
    jet = fa.side_branches.create("depth_tiny", aux_channels=3)
    assert jet.input_channels == 3 and jet(torch.rand(1, 3, 32, 32)).shape == (1, 64, 2, 2)
    with pytest.raises(FusionAdapterError, match=r"expects \(B, 1, H, W\)"):
        fa.side_branches.create("depth_tiny")(torch.rand(1, 3, 32, 32))
    with pytest.raises(FusionAdapterError, match="at least one aux channel"):
        DepthResNetBranch(aux_channels=0)
    camo = fa.side_branches.create("camouflage_tiny")
    assert camo.side_input == "rgb" and camo.feature_info == [FeatureInfo(128, 16, "encoder")]


def test_aux_normalisation_is_the_branchs_own() -> None:
    side = fa.side_branches.create("depth_tiny")
    assert side.aux_normalisation == {"mean": [GREY_MEAN], "std": [GREY_STD]}
    assert fa.side_branches.create("depth_tiny", aux_channels=3).aux_normalisation["mean"] == [0.485, 0.456, 0.406]
    aux = torch.rand(2, 1, 32, 32)
    expected = side.backbone((aux - GREY_MEAN) / GREY_STD)["layer3"]
    assert torch.allclose(side(aux), expected, atol=1e-6)
    custom = fa.side_branches.create("depth_tiny", aux_mean=0.0, aux_std=1.0)
    custom.load_state_dict(side.state_dict())
    assert torch.allclose(custom(aux), side.backbone(aux)["layer3"], atol=1e-6)


def test_run_sides_feeds_rgb_and_aux_branches_their_inputs() -> None:
    rgb_side, depth_side = fa.side_branches.create("trans2seg_tiny"), fa.side_branches.create("depth_tiny")
    images, aux = torch.randn(2, 3, 64, 64), torch.randint(0, 256, (2, 1, 64, 64)).float() * AUX_SCALE
    maps = run_sides([rgb_side, depth_side], images, aux)
    assert [tuple(m.shape) for m in maps] == [(2, 128, 4, 4), (2, 64, 4, 4)]
    assert torch.equal(maps[1], depth_side(aux))
    with pytest.raises(ContractError, match="reads 1 aux channel"):
        run_sides([rgb_side, depth_side], images)


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_loads_a_torchvision_resnet_checkpoint_averaging_conv1(tmp_path, suffix) -> None:
    source = _tiny_torchvision_resnet()
    state = {k: v for k, v in source.state_dict().items() if not k.endswith("num_batches_tracked")}  # old files
    path = tmp_path / f"resnet{suffix}"
    if suffix == ".pth":
        torch.save({"state_dict": {f"module.{k}": v for k, v in state.items()}}, path)
    else:
        from safetensors.torch import save_file

        save_file(state, str(path))
    grey = fa.side_branches.create("depth_tiny", checkpoint=path)
    report = grey.load_report
    assert report.ok and report.conv1_averaged and set(report.ignored) == {"classifier", "layer4"}
    loaded = grey.state_dict()
    assert torch.allclose(loaded["backbone.conv1.weight"], state["conv1.weight"].mean(1, keepdim=True))
    assert torch.equal(loaded["backbone.layer3.0.bn2.running_var"], state["layer3.0.bn2.running_var"])
    # three channels (JET): the very ResNet, up to layer3, on the branch's normalisation
    jet = fa.side_branches.create("depth_tiny", checkpoint=path, aux_channels=3)
    assert not jet.load_report.conv1_averaged
    aux = torch.rand(1, 3, 48, 48)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    assert torch.allclose(jet(aux), source((aux - mean) / std, output_layers=["layer3"])["layer3"], atol=1e-5)


def test_checkpoint_errors_list_the_keys_and_the_fix(tmp_path) -> None:
    state = _tiny_torchvision_resnet().state_dict()
    missing = {k: v for k, v in state.items() if k != "layer2.0.conv1.weight"}
    with pytest.raises(FusionAdapterError, match=r"missing 1 keys.*backbone\.layer2\.0\.conv1\.weight.*strict=False"):
        fa.side_branches.create("depth_tiny", checkpoint=missing)
    report = load_depth_resnet_weights(DepthResNetBranch(fa.side.depth.TINY), missing, strict=False)
    assert report.missing == ["backbone.layer2.0.conv1.weight"] and len(report.loaded) > 10
    with pytest.raises(FusionAdapterError, match=r"unexpected 1 keys: layer5\.weight"):
        fa.side_branches.create("depth_tiny", checkpoint={**state, "layer5.weight": torch.zeros(1)})
    with pytest.raises(FusionAdapterError, match="shape mismatch.*depth_resnet50 ResNet-50 ones"):
        fa.side_branches.create("depth_resnet18", checkpoint=state)
    one_channel = {**state, "conv1.weight": state["conv1.weight"][:, :1]}
    with pytest.raises(FusionAdapterError, match="conv1 reads 1 channel.*the branch's 3: set aux_channels"):
        fa.side_branches.create("depth_tiny", checkpoint=one_channel, aux_channels=3)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        fa.side_branches.create("depth_resnet50", checkpoint=tmp_path / "none.pth")
    with pytest.raises(FusionAdapterError, match="either pretrained=True or checkpoint"):
        fa.side_branches.create("depth_tiny", pretrained=True, checkpoint=tmp_path / "x.pth")


@pytest.mark.parametrize("name", ["depth_tiny", "camouflage_tiny"])
def test_bundled_weights_load_and_give_finite_features(name) -> None:
    from fusion_adapter.weights import bundled_weights

    side = fa.side_branches.create(name, pretrained=True)
    assert side.load_report.ok and side.frozen
    x = torch.rand(1, side.input_channels, 64, 64)
    assert torch.isfinite(side(x)).all()
    with safe_open(str(bundled_weights(name)), framework="pt") as handle:
        metadata = handle.metadata()
    assert metadata["branch"] == name and metadata["command"].startswith("fusion-adapter train-side")
    assert 0.0 < json.loads(metadata["result"])["miou"] <= 1.0


def test_find_sequences_reads_depth_and_filters_by_name(tmp_path) -> None:
    _write_rgbd(tmp_path)
    depth = find_mask_sequences(tmp_path, SideTrainConfig(branch="depth_tiny"))
    assert [s.name for s in depth] == ["camo_1", "camo_3", "plain_0", "plain_2"]
    assert depth[0].mask_paths[0].name == "00000001.png" and depth[0].frame(0).shape == (48, 48, 4)
    rgb = find_mask_sequences(tmp_path, SideTrainConfig(branch="camouflage_tiny", include=("camo_*",)))
    assert [s.name for s in rgb] == ["camo_1", "camo_3"]
    images, masks, names = load_frames(rgb, 32, 2, "rgb")
    assert (
        images.shape == (4, 3, 32, 32)
        and masks.shape == (4, 1, 32, 32)
        and [n["frames"] for n in names] == [[0], [2], [0], [2]]
    )
    assert load_frames(depth[:1], 32, 1, "depth")[0].shape == (1, 1, 32, 32)
    assert BRANCHES["depth_tiny"].reads == "depth" and BRANCHES["camouflage_tiny"].reads == "rgb"
    with pytest.raises(FileNotFoundError, match=r"no depthtrack sequences matching \['x\*'\].*depth/00000001.png"):
        find_mask_sequences(tmp_path, SideTrainConfig(branch="depth_tiny", include=("x*",)))


def test_train_side_depth_tiny_on_rgbd_frames(tmp_path, capsys) -> None:
    data, run = tmp_path / "data", tmp_path / "depth-run"
    _write_rgbd(data)
    code = main(
        [
            "train-side",
            "--data",
            str(data),
            "--out",
            str(run),
            "--branch",
            "depth_tiny",
            "--size",
            "32",
            "--epochs",
            "1",
            "--batch-size",
            "3",
            "--val-fraction",
            "0.25",
            "--json",
            "--no-progress",
        ]
    )
    out = run / "depth_tiny.safetensors"
    assert code == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert 0.0 <= result["miou"] <= 1.0 and result["train_frames"] == 9 and result["val_frames"] == 3
    with safe_open(str(out), framework="pt") as handle:
        metadata = handle.metadata()
    assert json.loads(metadata["depth_preprocessing"])["form"] == "gray"
    assert metadata["command"].startswith(f"fusion-adapter train-side --data {data} --out {run} --branch depth_tiny")
    side = fa.side_branches.create("depth_tiny", checkpoint=out)
    assert side.load_report.ok and side.load_report.ignored.keys() == {"head"}
    rebuilt = load_depth_branch(out)
    aux = torch.rand(1, 1, 32, 32)
    assert torch.equal(rebuilt(aux), side(aux))
