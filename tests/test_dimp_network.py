"""DiMP network: pytracking state-dict layout of dimp50/dimp18, checkpoints, bindings, dimp_tiny and its hook paths."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.binding import label_sigma
from fusion_adapter.trackers.dimp import DIMP18_CONFIG, DIMP50_CONFIG, TINY_CONFIG, DiMPnet, dimp_tiny
from tests.helpers import save_pytracking_checkpoint

DATA = Path(__file__).resolve().parent / "data"


def _save_pytracking_checkpoint(path: Path, state_dict: dict) -> None:
    save_pytracking_checkpoint(
        path, state_dict, "DiMPnet", ("dimpnet50", "ltr.models.tracking.dimpnet", {"filter_size": 4})
    )


@pytest.mark.parametrize(
    ("name", "backbone_fc", "clf_dim", "iou_dims"),
    [("dimp50", 2048, 512, (512, 1024)), ("dimp18", 512, 256, (128, 256))],
)
def test_full_size_keys_and_shapes_equal_pytracking(name, backbone_fc, clf_dim, iou_dims):
    expected = json.loads((DATA / "pytracking_state_dict_shapes.json").read_text())[name]
    net = fa.trackers.create(name)
    state = net.state_dict()
    assert [(k, list(v.shape)) for k, v in state.items()] == list(expected.items())  # same keys, shapes and order
    net.load_state_dict({k: torch.zeros(s) for k, s in expected.items()}, strict=True)
    assert net.feature_extractor.fc.weight.shape[1] == backbone_fc
    assert net.classifier.filter_initializer.filter_conv.weight.shape[:2] == (clf_dim, clf_dim)
    assert net.bb_regressor.input_dim == iou_dims
    assert not net.training and net.output_layers == ["layer2", "layer3"]
    assert net.config.feature_norm_scale == pytest.approx(math.sqrt(1 / (clf_dim * 16)))
    assert net.classifier.feature_extractor[-1].scale == pytest.approx(net.config.feature_norm_scale)


def test_released_configuration_values():
    for config in (DIMP50_CONFIG, DIMP18_CONFIG):
        optim = (config.filter_size, config.optim_iter, config.optim_init_step, config.optim_init_reg)
        assert optim == (4, 5, 0.9, 0.1)
        assert (config.num_dist_bins, config.bin_displacement, config.mask_init_factor) == (100, 0.1, 3.0)
        assert (config.feature_sz, config.stride, config.crop_size, config.score_sz) == (18, 16, 288, 19)
        assert config.gauss_sigma == label_sigma(0.25, 5.0, 18) == pytest.approx(0.9)
    assert TINY_CONFIG.gauss_sigma == pytest.approx(label_sigma(0.25, 5.0, 10))
    optimizer = dimp_tiny().classifier.filter_optimizer
    assert float(optimizer.log_step_length.detach().exp()) == pytest.approx(0.9)
    assert float(optimizer.filter_reg.detach()) == pytest.approx(0.1)
    d = torch.arange(100) * 0.1
    gauss = torch.exp(-0.5 * (d / TINY_CONFIG.gauss_sigma) ** 2)
    torch.testing.assert_close(optimizer.label_map_predictor.weight.flatten(), gauss - gauss.min())


def test_pytracking_checkpoint_loads_into_dimp_tiny_and_a_mismatch_names_the_keys(tmp_path):
    torch.manual_seed(0)
    reference = dimp_tiny().state_dict()
    path = tmp_path / "dimp_tiny_ep0050.pth.tar"
    _save_pytracking_checkpoint(path, reference)
    net = fa.trackers.create("dimp_tiny", checkpoint=path)
    for key, value in net.state_dict().items():
        assert torch.equal(value, reference[key]), key

    broken = {k: v for k, v in reference.items() if k != "bb_regressor.iou_predictor.bias"}
    broken["classifier.feature_extractor.9.weight"] = torch.zeros(1)
    _save_pytracking_checkpoint(tmp_path / "broken.pth.tar", broken)
    with pytest.raises(fa.FusionAdapterError) as info:
        fa.trackers.create("dimp_tiny", checkpoint=tmp_path / "broken.pth.tar")
    message = str(info.value)
    assert "DiMP checkpoint" in message and "dimp18" in message and "dimp50" in message
    assert "missing keys" in message and "bb_regressor.iou_predictor.bias" in message
    assert "unexpected keys" in message and "classifier.feature_extractor.9.weight" in message


def test_bindings_registered():
    assert fa.trackers.list("dimp*") == [
        "dimp18", "dimp18-layer3", "dimp50", "dimp50-layer3", "dimp_tiny", "dimp_tiny-layer3"]  # fmt: skip
    for name, dim, crop in (("dimp50", 512, 288), ("dimp18", 256, 288), ("dimp_tiny", 32, 160)):
        binding = fa.trackers.get(name)
        assert binding.hook_spec == fa.HookSpec("feature_extractor", "classifier.feature_extractor")
        assert (binding.feature_dim, binding.feature_stride, binding.crop.crop_size) == (dim, 16, crop)
        assert binding.crop.search_area_factor == 5.0 and binding.normalization == fa.IMAGENET
        assert callable(binding.tracker_factory) and binding.objective.crop is binding.crop
    with pytest.raises(TypeError, match="unknown DiMP option"):
        fa.trackers.create("dimp_tiny", filter_sz=3)


def test_layer3_bindings_fuse_the_backbone_layer3_that_both_heads_read():
    for name, dim in (("dimp50-layer3", 1024), ("dimp18-layer3", 256), ("dimp_tiny-layer3", 64)):
        binding = fa.trackers.get(name)
        assert binding.hook_spec == fa.HookSpec("feature_extractor", "feature_extractor", "layer3")
        assert (binding.feature_dim, binding.feature_norm) == (dim, "none")
        assert binding.build_network is fa.trackers.get(name.removesuffix("-layer3")).build_network
    torch.manual_seed(0)
    net = fa.trackers.create("dimp_tiny-layer3", pretrained=True)
    side = fa.side_branches.create("trans2seg_tiny")
    adapter = fa.FeatureFusionAdapter.for_tracker("dimp_tiny-layer3", side)
    images = torch.rand(1, 3, 160, 160)
    with torch.no_grad():
        raw = net.extract_backbone_features(images)
        fused = fa.attach(net, adapter, side, tracker="dimp_tiny-layer3")
        feat = net.extract_backbone_features(images)  # the images enter the hooked backbone: layer3 comes back fused
        clf, iou = net.extract_classification_feat(feat), net.get_backbone_bbreg_feat(feat)
        assert fused.hooks.fused_computed == 1
    assert torch.equal(feat["layer2"], raw["layer2"]) and not torch.allclose(feat["layer3"], raw["layer3"])
    assert not torch.allclose(clf, net.extract_classification_feat(raw))
    assert torch.equal(iou[0], net.get_backbone_bbreg_feat(raw)[0])
    assert not torch.allclose(iou[1], net.get_backbone_bbreg_feat(raw)[1])


def test_dimp_tiny_geometry_and_training_forward():
    torch.manual_seed(0)
    net = fa.trackers.create("dimp_tiny")
    assert isinstance(net, DiMPnet) and net.config.crop_size == 160
    assert sum(p.numel() for p in net.parameters()) < 2_000_000
    train, test = torch.randn(3, 2, 3, 160, 160), torch.randn(3, 2, 3, 160, 160)
    boxes = torch.tensor([60.0, 50.0, 40.0, 30.0]).expand(3, 2, 4).clone()
    proposals = (boxes.unsqueeze(2) + torch.randn(3, 2, 8, 4)).clone()
    with torch.no_grad():
        feat = net.extract_backbone_features(train[0])
        assert list(feat) == ["layer2", "layer3"]
        assert feat["layer2"].shape == (2, 32, 20, 20) and feat["layer3"].shape == (2, 64, 10, 10)
        clf = net.extract_classification_feat(feat)
        assert clf.shape == (2, 32, 10, 10)
        norm = clf.flatten(1).norm(dim=1)
        torch.testing.assert_close(norm, torch.full((2,), net.config.feature_norm_scale * math.sqrt(3200)))
        assert len(net.get_backbone_bbreg_feat(feat)) == 2
        scores, iou = net(train, test, boxes, proposals)
        flat_scores, flat_iou = net(train.flatten(0, 1), test.flatten(0, 1), boxes, proposals)
        fewer, _ = net(train, test, boxes, proposals, num_iter=2)
    assert len(scores) == net.config.optim_iter + 1 and len(fewer) == 3
    assert all(s.shape == (3, 2, 11, 11) for s in scores) and iou.shape == (3, 2, 8)
    for a, b in zip(scores, flat_scores):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(iou, flat_iou)
    with pytest.raises(fa.FusionAdapterError, match="train_imgs"):
        net(train[:2], test, boxes, proposals)


def test_every_classification_path_calls_the_feature_module_on_a_backbone_tensor():
    net = dimp_tiny()
    returned: list[torch.Tensor] = []
    received: list[torch.Tensor] = []
    hooks = [
        net.feature_extractor.register_forward_hook(lambda m, a, out: returned.extend(out.values())),
        net.classifier.feature_extractor.register_forward_hook(lambda m, a, out: received.append(a[0])),
    ]
    images = torch.randn(2, 3, 160, 160)
    try:
        with torch.no_grad():
            net(images.unsqueeze(1).expand(-1, 2, -1, -1, -1), images.unsqueeze(0), torch.rand(2, 2, 4) * 50 + 20,
                torch.rand(1, 2, 4, 4) * 50 + 20)
            assert len(received) == 2
            net.extract_classification_feat(net.extract_backbone_features(images))
            features = net.extract_features(images)
            assert list(features) == ["layer2", "layer3", "classification"]
            assert features["classification"].shape == (2, 32, 10, 10)
    finally:
        for hook in hooks:
            hook.remove()
    assert len(received) == 4
    assert all(any(r is t for t in returned) for r in received)  # the very tensors the backbone returned
