"""ATOM online tracker: invariants, the online classifier's learning, the fused feature path and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.eval import read_results
from fusion_adapter.trackers.atom.tracker import (
    ATOMTracker,
    ATOMTrackerParams,
    conv_same,
    gaussian_labels,
    normalize_features,
    upsample_scores,
)
from fusion_adapter.trackers.common import ATOM_AUGMENTATION, FLAGS, Localization
from tests.test_tomp_tracker import synthetic_sequence


def tiny() -> torch.nn.Module:
    torch.manual_seed(0)
    return fa.trackers.create("atom_tiny")


def run(tracker, images, boxes):
    """Initialise on frame 0, track the rest; (box, score, flag) per frame."""
    tracker.initialize(images[0], boxes[0])
    return [(*tracker.track(image), tracker.last_flag) for image in images[1:]]


def moving_square(frames: int, size: int = 40, step: tuple[int, int] = (5, 3), height: int = 240, width: int = 320,
                  seed: int = 3):
    """A textured square of constant size moving over dark noise; frames and x, y, w, h boxes."""
    rng = np.random.default_rng(seed)
    texture = rng.integers(128, 256, (size, size, 3), dtype=np.uint8)
    images, boxes = [], []
    for t in range(frames):
        image = rng.integers(0, 80, (height, width, 3), dtype=np.uint8)
        x, y = 40 + step[0] * t, 50 + step[1] * t
        image[y:y + size, x:x + size] = texture
        images.append(image)
        boxes.append((float(x), float(y), float(size), float(size)))
    return images, boxes


class HardNegativeAt(ATOMTracker):
    """The real tracker with the localisation flag forced to 'hard_negative' at chosen frames."""

    hard_frames: tuple[int, ...] = ()

    def _localize(self, scores, patch):
        result = super()._localize(scores, patch)
        if self.frame_num in self.hard_frames:
            return Localization("hard_negative", result.peak, result.max_score)
        return result


def test_score_grid_labels_and_upsampling_share_one_convention():
    # a target at the sample centre peaks at cell feature_sz / 2 (even filter); cell j sits at pixel j * stride
    labels = gaussian_labels(torch.tensor([[5.0, 5.0]]), (10, 10), 0.9)
    assert divmod(int(labels.argmax()), 10) == (5, 5) and float(labels.max()) == pytest.approx(1.0)
    scores = torch.randn(10, 10)
    up = upsample_scores(scores, 16, 0.0, (160, 160))
    assert up.shape == (160, 160)
    torch.testing.assert_close(up[::16, ::16], scores, atol=1e-5, rtol=1e-5)
    odd = upsample_scores(scores, 16, 0.5, (160, 160))  # odd filters: cell j at (j + 0.5) * stride
    torch.testing.assert_close(odd[8::16, 8::16], scores, atol=1e-5, rtol=1e-5)
    # 'same' correlation keeps the grid: a filter with one tap at (k // 2, k // 2) is the identity
    feat = torch.randn(2, 3, 10, 10)
    filt = torch.zeros(1, 3, 4, 4)
    filt[0, 1, 2, 2] = 1
    torch.testing.assert_close(conv_same(feat, filt)[:, 0], feat[:, 1])
    normed = normalize_features(feat * 7, 2.0)
    torch.testing.assert_close(normed.pow(2).flatten(1).mean(1), torch.ones(2))


def test_atom_tiny_with_random_weights_keeps_its_invariants():
    images, boxes = synthetic_sequence(frames=22, step=(3, 2))
    net = tiny()
    batches = []
    handle = net.feature_extractor.register_forward_hook(lambda m, a, out: batches.append(a[0].shape[0]))
    tracker = HardNegativeAt(net, sample_memory_size=36)
    tracker.hard_frames = (5,)
    tracker.initialize(images[0], boxes[0])
    init = tracker.init_losses
    assert len(init) == tracker.params.init_GN_iter + 1  # the loss at each linearisation and after the last step
    assert float(init[-1]) < 0.2 * float(init[0]) and bool((init[1:] <= init[:-1] + 1e-7).all())
    filters = [tracker.filter.clone()]
    height, width = images[0].shape[:2]
    initial = tracker.memory.num_init
    assert initial == 30  # identity, 4 shifts, flip, 5 blurs, 12 rotations, 7 dropout copies
    for image in images[1:]:
        box, score, flag = (*tracker.track(image), tracker.last_flag)
        filters.append(tracker.filter.clone())
        x, y, w, h = box
        assert np.isfinite(box).all() and np.isfinite(score) and w > 0 and h > 0 and flag in FLAGS
        visible_w, visible_h = min(x + w, width) - max(x, 0), min(y + h, height) - max(y, 0)
        assert visible_w >= 0.2 * w - 1e-6 and visible_h >= 0.2 * h - 1e-6  # target_inside_ratio
        assert all(np.isfinite(tracker.search_area_box)) and tracker.last_scores.shape == (160, 160)
        weights = tracker.memory.weights
        assert tracker.memory.num_stored <= 36 and float(weights.sum()) == pytest.approx(1.0, abs=1e-12)
        assert float(weights[:initial].sum()) >= 0.25 - 1e-12
    handle.remove()
    # the filter changes exactly at the hard negative and every train_skipping = 10 frames (frames 11, 21)
    changed = [frame for frame, (a, b) in enumerate(zip(filters, filters[1:]), start=2) if not torch.equal(a, b)]
    assert tracker.filter_update_frames == changed == [5, 11, 21]
    assert tracker.memory.num_stored == 36 and tracker.filter_optimizer.losses.shape == (tracker.params.CG_iter + 1,)
    # one backbone pass for the 23 augmented crops, then one per frame; layer3 every time
    assert batches == [23] + [1] * (len(images) - 1) and tracker.num_feature_extractions == len(images)


def test_online_classifier_follows_a_textured_square_with_random_weights():
    images, boxes = moving_square(frames=24)
    tracker = ATOMTracker(tiny(), use_iou_net=False)
    results = run(tracker, images, boxes)
    errors = []
    for (box, _, _), truth in zip(results, boxes[1:]):
        centre = np.array(box[:2]) + np.array(box[2:]) / 2
        errors.append(np.linalg.norm(centre - (np.array(truth[:2]) + 20)))
    errors = np.array(errors)
    # within a quarter of the target size all along a 134 px path (random features leave a small lag behind the
    # motion: the first frame's samples mostly hold the target at the centre; a still target is found exactly)
    assert (errors < 10).mean() >= 0.9, errors.round(1)
    assert errors[-1] < 10 and tracker.filter_update_frames == [11, 21]
    # the score map itself peaks on the square: its peak is the reported position
    peak = divmod(int(tracker.last_scores.argmax()), tracker.last_scores.shape[1])
    x0, y0, side, _ = tracker.search_area_box
    scale = side / tracker.sample_size
    found = np.array([x0 + peak[1] * scale, y0 + peak[0] * scale])
    assert np.linalg.norm(found - (np.array(boxes[-1][:2]) + 20)) < 10
    still_images, still_boxes = moving_square(frames=4, step=(0, 0))
    for (box, _, flag), truth in zip(run(ATOMTracker(tiny(), use_iou_net=False), still_images, still_boxes),
                                     still_boxes[1:]):
        assert np.abs(np.array(box) - truth).max() < 1 and flag == "normal"  # no offset in the score geometry


def test_fused_atom_tiny_fuses_every_layer3_and_disabled_is_bit_identical():
    images, boxes = synthetic_sequence(frames=6)
    net = tiny()
    plain = run(ATOMTracker(net), images, boxes)

    torch.manual_seed(1)
    side = fa.side_branches.create("module", module=torch.nn.Conv2d(3, 8, 16, stride=16), channels=8, stride=16)
    adapter = fa.FeatureFusionAdapter.for_tracker("atom_tiny", side, d_model=16, num_layers=1, nhead=2,
                                                  dim_feedforward=32, projection_dim=32)
    fused = fa.attach(net, adapter, side, tracker="atom_tiny")
    fused.train()
    tracker = fa.trackers.get("atom_tiny").tracker_factory(fused)  # finds the ATOMnet inside the FusedModel
    assert not adapter.training and tracker.inner.__dict__ is net.__dict__  # the network (or a view sharing its state)
    image_calls, feature_calls = fused.hooks.calls()
    computed = fused.hooks.fused_computed
    fused_results = run(tracker, images, boxes)
    image_after, feature_after = fused.hooks.calls()
    # every feature extraction (the augmented first-frame batch, each search crop) went through the adapter
    assert feature_after - feature_calls == image_after - image_calls == tracker.num_feature_extractions == len(images)
    assert fused.hooks.fused_computed - computed == 23 + len(images) - 1  # each crop's layer3 fused once
    assert all(np.isfinite(box).all() and np.isfinite(score) for box, score, _ in fused_results)
    assert any(abs(f[1] - p[1]) > 1e-6 for f, p in zip(fused_results, plain))  # fusion changed the scores

    with fused.disabled():
        disabled = run(ATOMTracker(fused), images, boxes)
    assert disabled == plain  # boxes, scores and flags bit for bit
    fused.detach()


def test_runs_a_synthetic_benchmark_sequence_through_the_runner(synthetic_tiny, tmp_path):
    sequence = fa.data.load_totb(synthetic_tiny)["Beaker_1"]
    summary = fa.eval.run_tracker(lambda: fa.trackers.get("atom_tiny").tracker_factory(tiny()), [sequence],
                                  tmp_path / "atom", progress=False)
    assert summary.tracked == ["Beaker_1"] and summary.frames == len(sequence)
    boxes = read_results(tmp_path / "atom" / "Beaker_1.txt")
    assert boxes.shape == (len(sequence), 4) and np.isfinite(boxes).all() and (boxes[:, 2:] > 0).all()


def test_parameters_follow_the_atom_parameter_file_and_bad_input_is_refused():
    p = ATOMTrackerParams()
    assert (p.search_area_scale, p.border_mode, p.compressed_dim, p.filter_size) == (5.0, "replicate", 64, 4)
    assert (p.filter_reg, p.projection_reg, p.output_sigma_factor, p.normalize_power) == (0.1, 1e-4, 0.25, 2.0)
    assert (p.init_GN_iter, p.init_CG_iter, p.CG_iter, p.post_init_CG_iter, p.hard_negative_CG_iter) == (6, 60, 5, 0, 5)
    assert (p.train_skipping, p.sample_memory_size, p.learning_rate, p.init_samples_minimum_weight) == (
        10, 250, 0.01, 0.25)
    assert (p.fletcher_reeves, p.standard_alpha, p.direction_forget_factor) == (False, True, 0.0)
    assert p.response_activation == ("mlu", 0.05) and p.hard_negative_learning_rate == 0.02
    assert (p.iounet_k, p.num_init_random_boxes, p.box_refinement_iter, p.maximal_aspect_ratio) == (3, 9, 5, 6.0)
    assert p.augmentation.random_shift_factor == pytest.approx(1 / 3)
    assert ATOM_AUGMENTATION.num_samples == 30
    assert ATOMTrackerParams(CG_forgetting_rate=50).direction_forget_factor == pytest.approx(0.99 ** 50)
    net = tiny()
    assert ATOMTracker(net).sample_size == 160 and ATOMTracker(net).feature_sz == 10
    images, boxes = synthetic_sequence(frames=2)
    tracker = ATOMTracker(net, use_augmentation=False, init_CG_iter=6)
    with pytest.raises(RuntimeError, match="initialize"):
        tracker.track(images[0])
    with pytest.raises(RuntimeError, match="inference_mode"), torch.inference_mode():
        tracker.initialize(images[0], boxes[0])
    with pytest.raises(ValueError, match="positive"):
        tracker.initialize(images[0], (10, 10, 0, 5))
    tracker.initialize(images[0].mean(axis=2).astype(np.uint8), boxes[0])  # grayscale is replicated
    assert tracker.memory.num_init == 1
    with pytest.raises(ValueError, match="differs from the first frame"):
        tracker.track(images[1][:200])
    with pytest.raises(TypeError, match="unknown ATOM tracker parameter"):
        ATOMTracker(net, init_cg_iter=3)
    with pytest.raises(ValueError, match="response_activation"):
        ATOMTracker(net, response_activation="tanh")
    with pytest.raises(ValueError, match="mlu"):
        ATOMTracker(net, response_activation=("mlu", 0))
    with pytest.raises(ValueError, match="multiple of the network's stride"):
        ATOMTracker(net, image_sample_size=150)
    with pytest.raises(ValueError, match="sample_memory_size"):
        ATOMTracker(net, sample_memory_size=30)
    with pytest.raises(TypeError, match="not an ATOM network"):
        ATOMTracker(torch.nn.Linear(2, 2))


@pytest.mark.parametrize(
    "options",
    [
        {"update_projection_matrix": False, "response_activation": "none", "CG_forgetting_rate": 50},
        {"iounet_augmentation": True, "box_refinement_space": "relative", "box_refinement_step_length": (0.03, 0.03),
         "border_mode": "inside_major", "patch_max_scale_change": 1.5},
        {"update_classifier": False, "advanced_localization": False, "filter_size": 3},
    ],
    ids=["fixed projection", "iou augmentation + inside_major", "no learning, odd filter"],
)
def test_options_track(options):
    images, boxes = synthetic_sequence(frames=12, step=(3, 2))
    tracker = ATOMTracker(tiny(), **options)
    results = run(tracker, images, boxes)
    assert all(np.isfinite(box).all() and np.isfinite(score) and flag in FLAGS for box, score, flag in results)
    assert (tracker.memory is None) == (not options.get("update_classifier", True))
    assert tracker.filter_update_frames == ([] if tracker.memory is None else [11])
    assert len(tracker.init_losses) > 1 and float(tracker.init_losses[-1]) < float(tracker.init_losses[0])
