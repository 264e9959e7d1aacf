"""DiMP online tracker: geometry with oracle scores and IoUs, online learning schedule, fusion, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.eval.runner import track_sequence
from fusion_adapter.trackers.common import FLAGS
from fusion_adapter.trackers.dimp.tracker import DiMPTracker, DiMPTrackerParams
from tests.test_tomp_tracker import iou, synthetic_sequence


class OracleDiMP(DiMPTracker):
    """The real tracking procedure with perfect target scores (a Gaussian at the true centre) and a perfect IoU
    predictor: a smooth peak in [-1, 1] at the true box (the IoU-Net's range; the true IoU's kink at its maximum
    would make constant-size gradient steps oscillate around it)."""

    true_box: tuple[float, float, float, float]
    distractor_frames: tuple[int, ...] = ()

    def _true_box_in_sample(self) -> torch.Tensor:
        x0, y0, side, _ = self.search_area_box
        scale = side / self.sample_size
        x, y, w, h = self.true_box
        return torch.tensor([(x - x0) / scale, (y - y0) / scale, w / scale, h / scale])

    def _scores(self, test_x):
        box = self._true_box_in_sample()
        n = self.feature_sz + (self.filter_size + 1) % 2
        centre = (box[:2] + box[2:] / 2) / self.stride - self._cell_offset()  # (x, y) in cells
        grid = torch.arange(n, dtype=torch.float32)
        scores = torch.exp(-0.5 * ((grid.view(-1, 1) - centre[1]) ** 2 + (grid.view(1, -1) - centre[0]) ** 2))
        if self.frame_num in self.distractor_frames:  # a weaker peak far away: a hard negative
            far = (torch.round(centre) + n // 2).long() % n
            scores[far[1], far[0]] = 0.55
        return scores.to(test_x)

    def _iou_predictor(self, backbone):
        box = self._true_box_in_sample()
        box = box.to(self.device)
        return lambda proposals: 2 * torch.exp(-4 * (((proposals - box) / box[2:].repeat(2)) ** 2).sum(-1)) - 1


def tiny() -> torch.nn.Module:
    torch.manual_seed(0)
    return fa.trackers.create("dimp_tiny")


def run(tracker, images, boxes):
    """Initialise on frame 0, track the rest; (box, score, flag) per frame (``true_box`` feeds the oracles)."""
    tracker.initialize(images[0], boxes[0])
    results = []
    for image, box in zip(images[1:], boxes[1:]):
        tracker.true_box = box
        results.append((*tracker.track(image), tracker.last_flag))
    return results


@pytest.mark.parametrize("border_mode", ["replicate", "inside_major"])
@pytest.mark.parametrize(
    "start,step,size",
    [((60, 70), (9, 4), 32), ((276, 4), (0, 1), 34), ((100, 60), (2, 2), 70)],
    ids=["middle", "top-right corner", "crop larger than the image"],
)
def test_tracking_geometry_follows_the_target(start, step, size, border_mode):
    images, boxes = synthetic_sequence(frames=8, start=start, step=step, size=size)
    # 20 refinement steps converge on the oracle's peak: any geometry error would show as IoU < 1
    tracker = OracleDiMP(tiny(), border_mode=border_mode, patch_max_scale_change=1.5, box_refinement_iter=20)
    for (box, score, flag), truth in zip(run(tracker, images, boxes), boxes[1:]):
        assert iou(box, truth) > 0.99, (box, truth)
        assert score > 0.5 and flag == "normal"
    assert tracker.memory.num_stored == tracker.params.augmentation.num_samples + len(images) - 1


def test_filter_learns_every_train_skipping_frames_and_after_hard_negatives():
    images, boxes = synthetic_sequence(frames=45, start=(40, 40), step=(3, 2), size=30)
    tracker = OracleDiMP(tiny(), sample_memory_size=20)
    tracker.distractor_frames = (7,)
    tracker.initialize(images[0], boxes[0])
    filters = [tracker.filter]
    initial_samples = tracker.memory.num_init
    assert initial_samples == 15  # identity, 4 shifts, flip, 3 blurs, 4 rotations, 2 dropout copies
    for image, box in zip(images[1:], boxes[1:]):
        tracker.true_box = box
        tracker.track(image)
        filters.append(tracker.filter)
        weights = tracker.memory.weights
        assert tracker.memory.num_stored <= 20
        assert float(weights.sum()) == pytest.approx(1.0, abs=1e-12)
        assert float(weights[:initial_samples].sum()) >= 0.25 - 1e-12
        assert tracker.last_flag == ("hard_negative" if tracker.frame_num == 7 else "normal")
    assert tracker.filter_update_frames == [7, 21, 41]
    changed = [frame for frame, (a, b) in enumerate(zip(filters, filters[1:]), start=2) if a is not b]
    assert changed == [7, 21, 41]
    assert tracker.memory.features.shape[0] == 20


def test_plain_dimp_tiny_with_random_weights_keeps_its_invariants():
    images, boxes = synthetic_sequence(frames=24, step=(3, 2))
    net = tiny()
    batches = []
    handle = net.classifier.feature_extractor.register_forward_hook(lambda m, a, out: batches.append(a[0].shape[0]))
    tracker = fa.trackers.get("dimp_tiny").tracker_factory(net)
    results = run(tracker, images, boxes)
    handle.remove()
    height, width = images[0].shape[:2]
    for box, score, flag in results:
        x, y, w, h = box
        assert np.isfinite(box).all() and np.isfinite(score) and w > 0 and h > 0 and flag in FLAGS
        visible_w = min(x + w, width) - max(x, 0)
        visible_h = min(y + h, height) - max(y, 0)
        assert visible_w >= 0.2 * w - 1e-6 and visible_h >= 0.2 * h - 1e-6  # target_inside_ratio
        assert all(np.isfinite(tracker.search_area_box))
    # classification features: once for the 13 augmented first-frame crops, then once per frame
    assert batches == [13] + [1] * (len(images) - 1) and tracker.num_classification_calls == len(images)
    assert tracker.memory.num_stored <= tracker.params.sample_memory_size

    always = DiMPTracker(tiny(), advanced_localization=False)  # every frame 'normal': learning on schedule
    run(always, *synthetic_sequence(frames=22))
    assert always.filter_update_frames == [21] and always.memory.num_stored == 15 + 21


def test_fused_dimp_tiny_fuses_every_classification_feature_and_disabled_is_bit_identical():
    images, boxes = synthetic_sequence(frames=8)
    net = tiny()
    plain = run(DiMPTracker(net), images, boxes)

    side = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, stride=8, padding=1), torch.nn.ReLU())
    adapter = fa.FeatureFusionAdapter(main_dim=32, side_dims=(8,), d_model=32, num_layers=1, nhead=4,
                                      dim_feedforward=64)
    fused = fa.attach(net, adapter, side, spec=fa.HookSpec("feature_extractor", "classifier.feature_extractor"))
    fused.train()
    tracker = fa.trackers.get("dimp_tiny").tracker_factory(fused)  # a FusedModel is a DiMP network too
    assert not adapter.training
    image_calls, feature_calls = fused.hooks.calls()
    fused_results = run(tracker, images, boxes)
    image_after, feature_after = fused.hooks.calls()
    assert feature_after - feature_calls == tracker.num_classification_calls == len(images)
    assert image_after - image_calls == len(images)  # one backbone pass per frame (all augmented crops in one)
    assert all(np.isfinite(box).all() and np.isfinite(score) for box, score, _ in fused_results)
    assert any(abs(f[1] - p[1]) > 1e-6 for f, p in zip(fused_results, plain))  # fusion changed the scores

    with fused.disabled():
        disabled = run(DiMPTracker(fused), images, boxes)
    assert disabled == plain  # boxes, scores and flags bit for bit
    fused.detach()


def test_runs_a_synthetic_benchmark_sequence(synthetic_tiny):
    sequence = fa.data.load_totb(synthetic_tiny)["Beaker_1"]
    tracker = fa.trackers.get("dimp_tiny").tracker_factory(tiny())
    boxes, times = track_sequence(tracker, sequence)
    assert boxes.shape == (len(sequence), 4) and np.isfinite(boxes).all() and (boxes[:, 2:] > 0).all()
    assert len(times) == len(sequence)


def test_parameters_and_bad_input():
    params = DiMPTrackerParams()
    assert (params.net_opt_iter, params.net_opt_update_iter, params.net_opt_hn_iter, params.train_skipping) == (
        10, 2, 1, 20)
    assert (params.sample_memory_size, params.learning_rate, params.init_samples_minimum_weight) == (50, 0.01, 0.25)
    assert (params.box_refinement_iter, params.box_refinement_step_length, params.iounet_k) == (5, 1.0, 3)
    net = tiny()
    assert DiMPTracker(net).sample_size == net.config.crop_size
    images, boxes = synthetic_sequence(frames=2)
    tracker = DiMPTracker(net)
    with pytest.raises(RuntimeError, match="initialize"):
        tracker.track(images[0])
    with pytest.raises(ValueError, match="positive"):
        tracker.initialize(images[0], (10, 10, 0, 5))
    with pytest.raises(TypeError, match="uint8"):
        tracker.initialize(images[0].astype(np.float32), boxes[0])
    tracker.initialize(images[0].mean(axis=2).astype(np.uint8), boxes[0])  # grayscale is replicated
    with pytest.raises(ValueError, match="differs from the first frame"):
        tracker.track(images[1][:200])
    with pytest.raises(TypeError, match="unknown DiMP tracker parameter"):
        DiMPTracker(net, net_opt_iters=3)
    with pytest.raises(ValueError, match="border_mode"):
        DiMPTracker(net, border_mode="zeros")
    with pytest.raises(ValueError, match="multiple of the network's stride"):
        DiMPTracker(net, image_sample_size=150)
    with pytest.raises(ValueError, match="sample_memory_size"):
        DiMPTracker(net, sample_memory_size=10)
    with pytest.raises(TypeError, match="not a DiMP network"):
        DiMPTracker(fa.trackers.create("tomp_tiny"))


@pytest.mark.parametrize(
    "options",
    [
        {"iounet_augmentation": True, "box_refinement_space": "relative", "box_refinement_step_length": (0.03, 0.03)},
        {"use_augmentation": False, "score_preprocess": "exp", "border_mode": "inside_major"},
        {"use_iou_net": False, "update_classifier": False},
    ],
    ids=["iou augmentation + relative space", "no augmentation, exp scores", "classifier only, no learning"],
)
def test_options_track_with_oracle_geometry(options):
    images, boxes = synthetic_sequence(frames=5)
    tracker = OracleDiMP(tiny(), **options)
    results = run(tracker, images, boxes)
    assert all(np.isfinite(box).all() and flag == "normal" for box, _, flag in results)
    if options.get("use_iou_net", True):
        assert all(iou(box, truth) > 0.7 for (box, _, _), truth in zip(results, boxes[1:]))
    assert (tracker.memory is None) == (not options.get("update_classifier", True))
