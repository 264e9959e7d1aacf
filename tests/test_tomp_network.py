"""ToMP network: pytracking state-dict compatibility, numerical parity of the head, bindings, tomp_tiny."""

from __future__ import annotations

import json
import math

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file
from torch import nn

import fusion_adapter as fa
from fusion_adapter.nn import InstanceL2Norm
from fusion_adapter.nn.position_encoding import LinearSinePositionEncoding
from fusion_adapter.trackers.tomp import tomp_tiny
from fusion_adapter.trackers.tomp.network import (
    DenseBoxRegressor,
    FilterPredictor,
    Head,
    LinearFilterClassifier,
    Transformer,
)
from tests.helpers import DATA as FIXTURES


@pytest.mark.parametrize("name", ["tomp50", "tomp101"])
def test_random_state_dict_from_pytracking_shapes_loads_strictly(name):
    shapes = json.loads((FIXTURES / "pytracking_state_dict_shapes.json").read_text())[name]
    generator = torch.Generator().manual_seed(0)
    state = {
        k: torch.randint(0, 100, tuple(s), generator=generator) if k.endswith("num_batches_tracked")
        else torch.rand(tuple(s), generator=generator)
        for k, s in shapes.items()
    }
    net = fa.trackers.create(name)
    net.load_state_dict(state, strict=True)
    assert torch.equal(net.head.feature_extractor[0].weight, state["head.feature_extractor.0.weight"])
    assert net.head.filter_predictor.query_embed_fg_decoder is net.head.filter_predictor.query_embed_fg


def _parity_head(config: str) -> Head:
    assert "d_model=32 nhead=4 num_encoder_layers=1 num_decoder_layers=1 dim_feedforward=64 feature_sz=6" in config
    assert "use_test_frame_encoding=False" in config
    transformer = Transformer(d_model=32, nhead=4, num_encoder_layers=1, num_decoder_layers=1, dim_feedforward=64)
    features = nn.Sequential(nn.Conv2d(1024, 32, 3, padding=1, bias=False), InstanceL2Norm(scale=math.sqrt(1 / 32)))
    return Head(FilterPredictor(transformer, feature_sz=6), features, LinearFilterClassifier(32), DenseBoxRegressor(32))


def test_head_numerical_parity_with_pytracking():
    path = FIXTURES / "tomp_head_small_parity.safetensors"
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    assert meta["call"].startswith("head(train_feat, test_feat, train_bb, train_label, train_ltrb_target)")
    tensors = load_file(str(path))
    head = _parity_head(meta["config"])
    head.load_state_dict({k[len("state_dict."):]: v for k, v in tensors.items() if k.startswith("state_dict.")}, strict=True)
    head.eval()
    inputs = [tensors[f"input.{n}"] for n in ("train_feat", "test_feat", "train_bb", "train_label", "train_ltrb_target")]
    with torch.no_grad():
        scores, boxes = head(*inputs)
        test_head_feat = head.feature_extractor(tensors["input.test_feat"])
    torch.testing.assert_close(scores, tensors["output.target_scores"], atol=1e-5, rtol=0)
    torch.testing.assert_close(boxes, tensors["output.bbox_preds"], atol=1e-5, rtol=0)
    torch.testing.assert_close(test_head_feat, tensors["output.test_head_feat"], atol=1e-5, rtol=0)


def test_parallel_filters_match_separate_predictions():
    torch.manual_seed(0)
    net = tomp_tiny()
    fp = net.head.filter_predictor
    train = torch.randn(2, 1, 64, 10, 10)
    test = torch.randn(1, 1, 64, 10, 10)
    label = torch.rand(2, 1, 10, 10)
    ltrb = torch.rand(2, 1, 4, 10, 10)
    with torch.no_grad():
        cls_w, breg_w, cls_enc, breg_enc = net.head.get_filter_and_features_in_parallel(train, test, label, 1, ltrb)
        full_w, full_enc = fp(train, test, label, ltrb)
        first_w, first_enc = fp(train[:1], test, label[:1], ltrb[:1])
    torch.testing.assert_close(cls_w, full_w, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(cls_enc, full_enc, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(breg_w, first_w, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(breg_enc, first_enc, atol=1e-5, rtol=1e-5)


def test_position_encoding_layout():
    enc = LinearSinePositionEncoding(num_pos_feats=8, max_spatial_resolution=4)(4, 4)
    assert enc.shape == (16, 4, 4)
    depth, factor = 4, 4 / 4
    x = (torch.arange(4) + 0.5) / 4
    torch.testing.assert_close(enc[0, 0], torch.sin(factor * math.pi * x), atol=1e-5, rtol=0)  # sin(f1 x) along a row
    torch.testing.assert_close(enc[1, :, 0], torch.sin(factor * math.pi * x), atol=1e-5, rtol=0)  # sin(f1 y) down a column
    torch.testing.assert_close(enc[2 * depth, 0], torch.cos(factor * math.pi * x), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="even"):
        LinearSinePositionEncoding(7)


def test_bindings_registered():
    assert {"tomp50", "tomp101", "tomp_tiny"} <= set(fa.trackers.list("tomp*"))
    for name, dim, crop in (("tomp50", 256, 288), ("tomp101", 256, 288), ("tomp_tiny", 64, 160)):
        binding = fa.trackers.get(name)
        assert binding.hook_spec == fa.HookSpec("feature_extractor", "head.feature_extractor")
        assert (binding.feature_dim, binding.feature_stride, binding.crop.crop_size) == (dim, 16, crop)
        assert binding.crop.search_area_factor == 5.0 and callable(binding.tracker_factory)
        assert binding.objective.crop_size == crop


def test_tomp_tiny_training_forward_and_head_features():
    torch.manual_seed(0)
    net = fa.trackers.create("tomp_tiny")
    config = net.config
    assert config.d_model <= 64 and 128 <= config.crop_size <= 160
    assert not net.training
    train = torch.randn(2, 3, 3, 160, 160)
    test = torch.randn(1, 3, 3, 160, 160)
    with torch.no_grad():
        scores, boxes = net(train, test, torch.rand(2, 3, 4), torch.rand(2, 3, 10, 10), torch.rand(2, 3, 4, 10, 10))
        layer3 = net.extract_backbone_features(test[0])["layer3"]
        head_feat = net.head.feature_extractor(layer3)
    assert scores.shape == (1, 3, 10, 10) and boxes.shape == (1, 3, 4, 10, 10)
    assert bool((boxes > 0).all())
    assert layer3.shape == (3, 64, 10, 10) and head_feat.shape == (3, 64, 10, 10)
    norms = head_feat.flatten(1).norm(dim=1)
    torch.testing.assert_close(norms, torch.full_like(norms, math.sqrt(10 * 10)), rtol=1e-4, atol=1e-4)


def test_builder_options_and_errors():
    assert fa.trackers.create("tomp_tiny", d_model=32, nhead=2).config.d_model == 32
    with pytest.raises(TypeError, match="unknown ToMP option"):
        fa.trackers.create("tomp_tiny", d_modle=32)
    with pytest.raises(ValueError, match="not both"):
        fa.trackers.create("tomp_tiny", pretrained=True, checkpoint="x.safetensors")
    with pytest.raises(ValueError, match="divisible"):
        fa.trackers.create("tomp_tiny", d_model=30, nhead=4)
