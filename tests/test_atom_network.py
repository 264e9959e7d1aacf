"""ATOM network: pytracking state-dict layout of atom, checkpoints, bindings, atom_tiny and its hook paths."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.trackers.atom import ATOM_CONFIG, HOOK_SPEC, TINY_CONFIG, ATOMnet, atom_tiny
from tests.helpers import save_pytracking_checkpoint

DATA = Path(__file__).resolve().parent / "data"


def _save_pytracking_checkpoint(path: Path, state_dict: dict) -> None:
    save_pytracking_checkpoint(path, state_dict, "ATOMnet", ("atom_resnet18", "ltr.models.bbreg.atom", {}))


def test_keys_and_shapes_equal_pytracking():
    expected = json.loads((DATA / "pytracking_state_dict_shapes.json").read_text())["atom"]
    net = fa.trackers.create("atom")
    state = net.state_dict()
    assert [(k, list(v.shape)) for k, v in state.items()] == list(expected.items())  # same keys, shapes and order
    net.load_state_dict({k: torch.zeros(s) for k, s in expected.items()}, strict=True)
    assert "feature_extractor.layer4.1.conv2.weight" in state
    assert state["feature_extractor.fc.weight"].shape == (1000, 512)
    assert net.bb_regressor.input_dim == (128, 256) and net.bb_regressor.pred_input_dim == (256, 256)
    assert not net.training and net.output_layers == net.bb_regressor_layer == ["layer2", "layer3"]
    assert (ATOM_CONFIG.crop_size, ATOM_CONFIG.feature_dim, ATOM_CONFIG.stride) == (288, 256, 16)
    assert not any(p.requires_grad for p in net.feature_extractor.parameters())  # extractor_grad=False, as pytracking
    assert all(p.requires_grad for p in net.bb_regressor.parameters())


def test_pytracking_checkpoint_loads_into_atom_tiny_and_a_mismatch_names_the_keys(tmp_path):
    torch.manual_seed(0)
    reference = atom_tiny().state_dict()
    path = tmp_path / "atom_tiny_ep0040.pth.tar"
    _save_pytracking_checkpoint(path, reference)
    net = fa.trackers.create("atom_tiny", checkpoint=path)
    for key, value in net.state_dict().items():
        assert torch.equal(value, reference[key]), key

    broken = {k: v for k, v in reference.items() if k != "bb_regressor.iou_predictor.bias"}
    broken["bb_regressor.fc5_rt.weight"] = torch.zeros(1)
    _save_pytracking_checkpoint(tmp_path / "broken.pth.tar", broken)
    with pytest.raises(fa.FusionAdapterError) as info:
        fa.trackers.create("atom_tiny", checkpoint=tmp_path / "broken.pth.tar")
    message = str(info.value)
    assert "ATOM checkpoint" in message and "atom_tiny" in message
    assert "missing keys" in message and "bb_regressor.iou_predictor.bias" in message
    assert "unexpected keys" in message and "bb_regressor.fc5_rt.weight" in message


def test_bindings_registered():
    assert fa.trackers.list("atom*") == ["atom", "atom_tiny"]
    for name, dim, crop in (("atom", 256, 288), ("atom_tiny", 64, 160)):
        binding = fa.trackers.get(name)
        assert binding.hook_spec == HOOK_SPEC == fa.HookSpec("feature_extractor", "feature_extractor", "layer3")
        assert (binding.feature_dim, binding.feature_stride, binding.crop.crop_size) == (dim, 16, crop)
        assert binding.crop.search_area_factor == 5.0 and binding.normalization == fa.IMAGENET
        assert callable(binding.tracker_factory) and binding.objective.crop is binding.crop
    with pytest.raises(TypeError, match="unknown ATOM option"):
        fa.trackers.create("atom_tiny", filter_size=3)
    with pytest.raises(fa.FusionAdapterError, match="no bundled weights for 'atom'"):
        fa.trackers.create("atom", pretrained=True)
    with pytest.raises(fa.FusionAdapterError, match="unknown ATOM backbone"):
        fa.trackers.create("atom_tiny", backbone="vgg")


def test_atom_tiny_geometry_and_training_forward():
    torch.manual_seed(0)
    net = fa.trackers.create("atom_tiny")
    assert isinstance(net, ATOMnet) and net.config == TINY_CONFIG and net.config.crop_size == 160
    assert sum(p.numel() for p in net.parameters()) < 2_000_000
    assert all(p.requires_grad for p in net.parameters())  # trained from scratch: backbone too
    train, test = torch.randn(1, 2, 3, 160, 160), torch.randn(1, 2, 3, 160, 160)
    boxes = torch.tensor([60.0, 50.0, 40.0, 30.0]).expand(1, 2, 4).clone()
    proposals = boxes.unsqueeze(2) + 4 * torch.randn(1, 2, 16, 4)
    with torch.no_grad():
        feat = net.extract_backbone_features(train[0])
        assert list(feat) == ["layer2", "layer3"]
        assert feat["layer2"].shape == (2, 32, 20, 20) and feat["layer3"].shape == (2, 64, 10, 10)
        assert list(net.extract_features(train[0], ["layer3", "layer1"])) == ["layer3", "layer1"]
        iou = net(train, test, boxes, proposals)
        flat = net(train.flatten(0, 1), test.flatten(0, 1), boxes, proposals)
        two_test = net(train, torch.cat((test, test)), boxes, torch.cat((proposals, proposals)))
    assert iou.shape == (1, 2, 16) and bool(torch.isfinite(iou).all())
    torch.testing.assert_close(iou, flat)
    torch.testing.assert_close(two_test, torch.cat((iou, iou)))
    with pytest.raises(fa.FusionAdapterError, match="test_imgs"):
        net(train, test[:, :1], boxes, proposals)
    with pytest.raises(fa.FusionAdapterError, match="test_proposals"):
        net(train, test, boxes, proposals[0])
    with pytest.raises(fa.FusionAdapterError, match="lack"):
        net.get_backbone_bbreg_feat({"layer3": feat["layer3"]})


def test_every_feature_path_calls_the_backbone_module_on_the_images():
    net = atom_tiny()
    received: list[torch.Tensor] = []
    hook = net.feature_extractor.register_forward_hook(lambda m, args, out: received.append(args[0]))
    images = torch.randn(2, 3, 160, 160)
    try:
        with torch.no_grad():
            boxes = torch.rand(1, 2, 4) * 50 + 20
            net(images.unsqueeze(0), images.unsqueeze(0), boxes, boxes.unsqueeze(2))
            assert len(received) == 2
            net.extract_backbone_features(images)
            net.extract_features(images, ["layer2", "layer3"])
    finally:
        hook.remove()
    assert len(received) == 4 and all(r is images for r in received[2:])
