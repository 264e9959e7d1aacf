"""DiMP target classifier: pytracking state-dict layout, numerical parity of the training- and tracking-time calls,
the adjoint and gradients through the unrolled optimizer."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from fusion_adapter.nn import InstanceL2Norm
from fusion_adapter.trackers.dimp.classifier import (
    DiMPSteepestDescentGN,
    FilterInitializerLinear,
    LinearFilter,
    apply_feat_transpose,
    apply_filter,
    residual_basic_block,
    residual_bottleneck,
)

DATA = Path(__file__).resolve().parent / "data"
PARITY = DATA / "dimp_classifier_small_parity.safetensors"


def _classifier(
    feature_dim: int, backbone_dim: int, blocks: str, num_iter: int, num_dist_bins: int, bin_displacement: float,
    init_gauss_sigma: float, filter_size: int = 4,
) -> LinearFilter:
    scale = math.sqrt(1.0 / (feature_dim * filter_size * filter_size))
    if blocks == "basic":
        features = residual_basic_block(backbone_dim, 1, True, True, scale, feature_dim)
    else:
        features = residual_bottleneck(backbone_dim // 4, 0, True, True, scale, feature_dim)
    return LinearFilter(
        filter_size,
        FilterInitializerLinear(filter_size, feature_dim, 16, filter_norm=False),
        DiMPSteepestDescentGN(
            num_iter=num_iter, feat_stride=16, init_step_length=0.9, init_filter_reg=0.1,
            init_gauss_sigma=init_gauss_sigma, num_dist_bins=num_dist_bins, bin_displacement=bin_displacement,
            mask_init_factor=3.0,
        ),
        features,
    )


@pytest.mark.parametrize(("name", "dim", "backbone_dim", "blocks"), [
    ("dimp50", 512, 1024, "bottleneck"), ("dimp18", 256, 256, "basic"),
])
def test_full_size_state_dict_matches_pytracking(name, dim, backbone_dim, blocks):
    shapes = json.loads((DATA / "pytracking_state_dict_shapes.json").read_text())[name]
    prefix = "classifier."
    expected = {k[len(prefix):]: tuple(s) for k, s in shapes.items() if k.startswith(prefix)}
    clf = _classifier(dim, backbone_dim, blocks, num_iter=5, num_dist_bins=100, bin_displacement=0.1,
                      init_gauss_sigma=0.9)
    assert {k: tuple(v.shape) for k, v in clf.state_dict().items()} == expected
    assert isinstance(clf.feature_extractor[-1], InstanceL2Norm)
    assert clf.feature_extractor[-1].scale == pytest.approx(math.sqrt(1 / (dim * 16)))


def _parity() -> tuple[LinearFilter, dict[str, torch.Tensor], dict[str, str]]:
    with safe_open(str(PARITY), "pt") as f:
        meta = f.metadata()
    config = json.loads(meta["config"])
    assert (config["feature_dim"], config["filter_size"], config["feat_stride"]) == (32, 4, 16)
    t = load_file(str(PARITY))
    clf = _classifier(32, 32, "basic", config["num_iter"], config["num_dist_bins"], config["bin_displacement"], 1.0)
    prefix = "state_dict."
    clf.load_state_dict({k[len(prefix):]: v for k, v in t.items() if k.startswith(prefix)}, strict=True)
    return clf.eval(), t, meta


def _close(actual: torch.Tensor, expected: torch.Tensor, rtol: float = 0.0) -> None:
    torch.testing.assert_close(actual, expected, atol=1e-5, rtol=rtol)


def test_training_time_call_parity():
    clf, t, meta = _parity()
    assert meta["call"].startswith("Training time")
    n_seq = t["input.train_bb"].shape[1]
    with torch.no_grad():
        scores = clf(t["input.train_feat"], t["input.test_feat"], t["input.train_bb"])
        train_clf = clf.extract_classification_feat(t["input.train_feat"], n_seq)
        test_clf = clf.extract_classification_feat(t["input.test_feat"], n_seq)
        final, iterates, losses = clf.get_filter(train_clf, t["input.train_bb"])
        pooled = clf.filter_initializer.pool_targets(train_clf, t["input.train_bb"])
        init = clf.filter_initializer(train_clf, t["input.train_bb"])
        dist, label, mask, weight = clf.filter_optimizer.label_function(
            t["input.train_bb"], train_clf.shape[0], n_seq, (4, 4), (11, 11)
        )
    assert len(scores) == len(iterates) == len(losses) == clf.filter_optimizer.num_iter + 1
    _close(torch.stack(scores), t["output.test_scores"])
    _close(train_clf, t["output.train_feat_clf"])
    _close(test_clf, t["output.test_feat_clf"])
    _close(torch.stack(iterates), t["output.filter_iterates"])
    assert final is iterates[-1]
    _close(torch.stack(losses), t["output.losses"], rtol=1e-4)
    _close(pooled, t["output.init_pooled"])
    _close(init, t["output.init_filter"])
    for actual, name in ((dist, "dist_map"), (label, "label_map"), (mask, "target_mask"), (weight, "spatial_weight")):
        _close(actual, t[f"output.{name}"])


def test_tracking_time_calls_parity():
    clf, t, _ = _parity()
    with torch.no_grad():
        _, iterates, _ = clf.get_filter(t["input.track_init_feat"], t["input.track_init_bb"], num_iter=4)
        _close(torch.stack(iterates), t["output.track_init_filter_iterates"])
        update, update_iterates, losses = clf.filter_optimizer(
            iterates[-1], feat=t["input.track_memory_feat"], bb=t["input.track_memory_bb"],
            sample_weight=t["input.track_memory_weight"], num_iter=2, compute_losses=True,
        )
        _close(update, t["output.track_update_filter"])
        _close(torch.stack(losses), t["output.track_update_losses"], rtol=1e-4)
        _close(clf.classify(update, t["input.track_memory_feat"][:2]), t["output.track_scores"])
        assert len(update_iterates) == 3
        _, _, no_losses = clf.filter_optimizer(
            iterates[-1], feat=t["input.track_memory_feat"], bb=t["input.track_memory_bb"], compute_losses=False
        )
    assert no_losses == []


def test_apply_feat_transpose_is_the_adjoint_of_apply_filter():
    torch.manual_seed(0)
    feat = torch.randn(3, 2, 5, 9, 8, dtype=torch.float64)
    for fh, fw in ((4, 4), (3, 5), (1, 1)):
        w = torch.randn(2, 5, fh, fw, dtype=torch.float64)
        scores = apply_filter(feat, w)
        assert scores.shape == (3, 2, 9 + (fh + 1) % 2, 8 + (fw + 1) % 2)
        r = torch.randn_like(scores)
        lhs = (scores * r).sum()
        rhs = (w * apply_feat_transpose(feat, r, (fh, fw))).sum()
        torch.testing.assert_close(lhs, rhs)
    # 4-D features are one sequence.
    w = torch.randn(1, 5, 4, 4, dtype=torch.float64)
    torch.testing.assert_close(apply_filter(feat[:, 0], w), apply_filter(feat[:, :1], w))


def test_gradients_flow_through_the_unrolled_optimizer():
    clf, t, _ = _parity()
    clf.train()
    train_feat = t["input.train_feat"].clone().requires_grad_(True)
    test_feat = t["input.test_feat"].clone().requires_grad_(True)
    scores = clf(train_feat, test_feat, t["input.train_bb"])
    sum(s.square().mean() for s in scores[1:]).backward()
    for name, grad in (("train_feat", train_feat.grad), ("test_feat", test_feat.grad),
                       ("log_step_length", clf.filter_optimizer.log_step_length.grad),
                       ("filter_reg", clf.filter_optimizer.filter_reg.grad),
                       ("label_map_predictor", clf.filter_optimizer.label_map_predictor.weight.grad),
                       ("target_mask_predictor", clf.filter_optimizer.target_mask_predictor[0].weight.grad),
                       ("spatial_weight_predictor", clf.filter_optimizer.spatial_weight_predictor.weight.grad),
                       ("filter_conv", clf.filter_initializer.filter_conv.weight.grad),
                       ("feature_extractor", clf.feature_extractor[1].weight.grad)):
        assert grad is not None and bool(torch.isfinite(grad).all()), name
        assert float(grad.abs().sum()) > 0, name


def test_optimizer_gradcheck_in_features_and_filter():
    torch.manual_seed(0)
    opt = DiMPSteepestDescentGN(num_iter=2, feat_stride=16, init_step_length=0.9, init_filter_reg=0.1,
                                num_dist_bins=6, bin_displacement=0.5).double()
    feat = torch.randn(2, 2, 3, 6, 6, dtype=torch.float64, requires_grad=True)
    w0 = (0.1 * torch.randn(2, 3, 4, 4, dtype=torch.float64)).requires_grad_(True)
    bb = torch.tensor([[[30.0, 20.0, 40.0, 30.0], [10.0, 50.0, 20.0, 20.0]]] * 2, dtype=torch.float64)
    torch.autograd.gradcheck(lambda f, w: opt(w, f, bb, compute_losses=False)[0], (feat, w0))


def test_feature_block_builders():
    block = residual_basic_block(16, 2, True, True, 0.5, 8)
    assert [type(m).__name__ for m in block] == ["BasicBlock", "BasicBlock", "Conv2d", "InstanceL2Norm"]
    assert block(torch.randn(2, 16, 5, 5)).shape == (2, 8, 5, 5)
    assert [type(m).__name__ for m in residual_bottleneck(8, 1, False, True, 1.0, 4)] == ["Bottleneck", "Conv2d"]
    assert len(residual_basic_block(16, 1, l2norm=False)) == 1
    with pytest.raises(ValueError, match="final_conv"):
        residual_basic_block(16, 1, final_conv=False, out_dim=8)
