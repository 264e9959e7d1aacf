"""ToMP online tracker: geometry on a synthetic sequence, the memory call pattern, fusion, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.trackers.tomp.tracker import ToMPTracker
from fusion_adapter.trackers.tomp.training import gaussian_labels, ltrb_targets


def synthetic_sequence(frames: int = 10, size: int = 32, height: int = 240, width: int = 320, seed: int = 0,
                       start: tuple[int, int] = (60, 70), step: tuple[int, int] = (9, 4)):
    """A textured square moving (and growing slightly) over noise; returns frames and x, y, w, h boxes."""
    rng = np.random.default_rng(seed)
    texture = rng.integers(128, 256, (size + frames, size + frames, 3), dtype=np.uint8)
    images, boxes = [], []
    for t in range(frames):
        image = rng.integers(0, 80, (height, width, 3), dtype=np.uint8)
        x, y, side = start[0] + step[0] * t, start[1] + step[1] * t, size + t
        image[y:y + side, x:x + side] = texture[:side, :side]
        images.append(image)
        boxes.append((float(x), float(y), float(side), float(side)))
    return images, boxes


def iou(a, b) -> float:
    ax2, ay2, bx2, by2 = a[0] + a[2], a[1] + a[3], b[0] + b[2], b[1] + b[3]
    inter = max(0.0, min(ax2, bx2) - max(a[0], b[0])) * max(0.0, min(ay2, by2) - max(a[1], b[1]))
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


class OracleTracker(ToMPTracker):
    """The real tracking procedure with the head replaced by perfect outputs for a known box."""

    true_box: tuple[float, float, float, float]

    def _classify(self, test_x):
        x0, y0, side, _ = self.search_area_box
        scale = side / self.crop_size
        x, y, w, h = self.true_box
        box = torch.tensor([(x - x0) / scale, (y - y0) / scale, w / scale, h / scale])
        scores = gaussian_labels(box, self.feature_sz, self.stride, self.sigma)
        ltrb, _ = ltrb_targets(box, self.feature_sz, self.stride, self.crop_size)
        return scores.view(1, 1, self.feature_sz, self.feature_sz), ltrb.view(1, 1, 4, self.feature_sz, self.feature_sz)


@pytest.mark.parametrize(
    "start,step,size",
    [((60, 70), (9, 4), 32), ((276, 4), (0, 1), 34), ((4, 150), (2, 6), 40), ((100, 60), (2, 2), 70)],
    ids=["middle", "top-right corner", "left edge", "crop larger than the image"],
)
def test_tracking_geometry_follows_the_target_exactly(start, step, size):
    images, boxes = synthetic_sequence(frames=8, start=start, step=step, size=size)
    tracker = OracleTracker(fa.trackers.create("tomp_tiny"), conf_ths=0.5)
    tracker.initialize(images[0], boxes[0])
    for image, box in zip(images[1:], boxes[1:]):
        tracker.true_box = box
        predicted, score = tracker.track(image)
        assert iou(predicted, box) > 0.99, (predicted, box)
        assert score > 0.5 and tracker.last_flag == "normal"  # the peak cell is near, not on, the centre
    assert tracker.num_stored == 2  # first frame + latest confident frame


def test_crop_shows_the_target_where_the_box_says():
    images, boxes = synthetic_sequence(frames=1)
    tracker = ToMPTracker(fa.trackers.create("tomp_tiny"))
    tracker.initialize(images[0], boxes[0])
    tensor = tracker._to_tensor(images[0])
    patch, tl, side = tracker._crop(tensor, tracker.center, tracker.target_scale * tracker.crop_size)
    x, y, w, h = (tracker._box_in_crop(tl, side)).tolist()
    inside = patch[0, :, int(y) + 2:int(y + h) - 2, int(x) + 2:int(x + w) - 2]
    assert float(inside.min()) >= 120  # the bright texture
    assert float(patch[0, :, :int(y) - 2].max()) < 90  # only background noise above it


def test_plain_tomp_tiny_tracks_and_reruns_the_head_on_memory_frames():
    torch.manual_seed(0)
    images, boxes = synthetic_sequence()
    net = fa.trackers.create("tomp_tiny")
    batches = []
    handle = net.head.feature_extractor.register_forward_hook(lambda m, args, out: batches.append(args[0].shape[0]))
    tracker = fa.trackers.get("tomp_tiny").tracker_factory(net)
    tracker.initialize(images[0], boxes[0])
    results = [tracker.track(image) for image in images[1:]]
    handle.remove()
    height, width = images[0].shape[:2]
    for box, score in results:
        assert len(box) == 4 and all(np.isfinite(box)) and np.isfinite(score)
        assert box[0] >= 0 and box[1] >= 0 and box[0] + box[2] <= width + 1e-6 and box[1] + box[3] <= height + 1e-6
        assert box[2] > 0 and box[3] > 0
    # every frame: the memory (1 or 2 stored backbone maps) and the new crop go through head.feature_extractor
    assert len(batches) == 2 * (len(images) - 1)
    assert set(batches[0::2]) <= {1, 2} and set(batches[1::2]) == {1}


def test_fused_tomp_tiny_tracks():
    torch.manual_seed(0)
    images, boxes = synthetic_sequence(frames=6)
    net = fa.trackers.create("tomp_tiny")
    side = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, stride=8, padding=1), torch.nn.ReLU())
    adapter = fa.FeatureFusionAdapter(main_dim=64, side_dims=(8,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64)
    fused = fa.attach(net, adapter, side, tracker="tomp_tiny")
    tracker = fa.trackers.get("tomp_tiny").tracker_factory(fused)  # a FusedModel is a ToMP network too
    assert not adapter.training  # the tracker put the fused model, adapter included, in eval mode
    tracker.initialize(images[0], boxes[0])
    fused_results = [tracker.track(image) for image in images[1:]]
    assert all(np.isfinite(box).all() and np.isfinite(score) for box, score in fused_results)
    assert fused.hooks.calls()[1] >= 2 * (len(images) - 1)  # memory and test features were fused
    assert fused.hooks.fused_reused > 0  # memory frames re-run through the head reuse their fused features
    with fused.disabled():
        plain = ToMPTracker(net)
        plain.initialize(images[0], boxes[0])
        plain_results = [plain.track(image) for image in images[1:]]
    assert any(abs(f[1] - p[1]) > 1e-6 for f, p in zip(fused_results, plain_results))  # fusion changed the scores
    fused.train()
    through_wrapper = fused.online_tracker()
    assert not adapter.training  # regression: the bare net was passed and the adapter kept dropout on
    through_wrapper.initialize(images[0], boxes[0])
    assert np.isfinite(through_wrapper.track(images[1])[1])
    fused.detach()


def test_bad_input_errors_and_conversions():
    images, boxes = synthetic_sequence(frames=2)
    tracker = ToMPTracker(fa.trackers.create("tomp_tiny"))
    with pytest.raises(RuntimeError, match="initialize"):
        tracker.track(images[0])
    for bad, message in (
        ((10, 10, 0, 5), "positive"),
        ((10, 10, 5, -1), "positive"),
        ((float("nan"), 10, 5, 5), "NaN"),
        ((400, 10, 5, 5), "outside"),
        ((-20, -20, 10, 10), "outside"),
        ((1, 2, 3), "four numbers"),
    ):
        with pytest.raises(ValueError, match=message):
            tracker.initialize(images[0], bad)
    with pytest.raises(TypeError, match="uint8"):
        tracker.initialize(images[0].astype(np.float32), boxes[0])
    with pytest.raises(TypeError, match="numpy"):
        tracker.initialize(torch.zeros(240, 320, 3), boxes[0])
    with pytest.raises(ValueError, match="HxWx3"):
        tracker.initialize(images[0][None], boxes[0])
    gray = images[0].mean(axis=2).astype(np.uint8)
    tracker.initialize(gray, boxes[0])  # grayscale is replicated to RGB
    rgba = np.concatenate([images[1], np.full((240, 320, 1), 255, np.uint8)], axis=2)
    assert np.isfinite(tracker.track(rgba)[1])  # RGBA loses its alpha channel
    with pytest.raises(ValueError, match="differs from the first frame"):
        tracker.track(images[1][:200])
    with pytest.raises(TypeError, match="unknown ToMP tracker parameter"):
        ToMPTracker(fa.trackers.create("tomp_tiny"), conf_thresh=0.5)
    with pytest.raises(ValueError, match="border_mode"):
        ToMPTracker(fa.trackers.create("tomp_tiny"), border_mode="zeros")


def test_memory_of_the_first_frame_only():
    images, boxes = synthetic_sequence(frames=4)
    tracker = OracleTracker(fa.trackers.create("tomp_tiny"), sample_memory_size=1, conf_ths=0.0)
    tracker.initialize(images[0], boxes[0])
    for image, box in zip(images[1:], boxes[1:]):
        tracker.true_box = box
        assert iou(tracker.track(image)[0], box) > 0.99
    assert tracker.num_stored == 1
