"""OSTrack's online tracker: ``tests/data/ostrack_tracker_small_ce`` holds OSTrack's own tracker
(``lib/test/tracker/ostrack.py``) run with a small CE network on 12 frames (template crop, the first search crops,
every score map, every box); fused, the tracker goes through the adapter, and disabled it is the plain tracker."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import fusion_adapter as fa
from fusion_adapter.eval.results import read_results
from fusion_adapter.trackers.ostrack import OSTrackTracker, sample_target
from fusion_adapter.trackers.ostrack.tracker import clip_box, hann2d
from tests.helpers import DATA

SMALL = dict(embed_dim=64, depth=4, num_heads=4, head_channels=32, ce_loc=[1, 2])


def _recorded_run(tensors: dict[str, torch.Tensor]) -> tuple[list, list, list, torch.Tensor]:
    net = fa.trackers.create("ostrack256", **SMALL)
    net.load_state_dict({k[len("net.") :]: v for k, v in tensors.items() if k.startswith("net.")})
    calls = []
    net.register_forward_hook(lambda m, args, kwargs, out: calls.append((kwargs, out)), with_kwargs=True)
    tracker = fa.trackers.get("ostrack256").tracker_factory(net)
    frames = tensors["frames"].numpy()
    tracker.initialize(frames[0], tensors["boxes"][0].tolist())
    results = [tracker.track(frame) for frame in frames[1:]]
    return results, calls, [tracker.template, tracker.template_mask], frames


def test_reproduces_ostracks_own_tracker_box_by_box():
    tensors = load_file(str(DATA / "ostrack_tracker_small_ce.safetensors"))
    meta = json.loads((DATA / "ostrack_tracker_small_ce.json").read_text())
    assert meta["params"]["search_factor"] == 4.0 and meta["params"]["clip_box_margin"] == 10
    results, calls, (template, mask), _ = _recorded_run(tensors)
    torch.testing.assert_close(template, tensors["template_crop"], atol=1e-6, rtol=0)
    assert torch.equal(mask, tensors["ce_template_mask"])
    for (kwargs, _), expected in zip(calls, tensors["search_crops_first3"]):
        torch.testing.assert_close(kwargs["search"][0], expected, atol=1e-6, rtol=0)
        assert kwargs["ce_template_mask"] is mask and torch.equal(kwargs["template"], template)
    window = hann2d(16)
    for (_, out), expected, (box, score), gt in zip(calls, tensors["score_maps"], results, tensors["boxes"][1:]):
        torch.testing.assert_close(out["score_map"][0], expected, atol=1e-5, rtol=0)
        np.testing.assert_allclose(box, gt.numpy(), atol=1e-3, rtol=0)
        assert score == pytest.approx(float((window * expected).max()), abs=1e-5)


def test_crops_pad_with_zeros_and_boxes_stay_inside_the_image():
    image = np.full((40, 60, 4), 200, np.uint8)
    crop, factor = sample_target(image, [50, 30, 10, 8], 2.0, 32)
    assert crop.shape == (32, 32, 4) and factor == pytest.approx(32 / 18)
    assert crop[-1, -1].tolist() == [0, 0, 0, 0] and crop[0, 0].tolist() == [200] * 4
    assert clip_box([55.0, -5.0, 30.0, 3.0], 40, 60, margin=10) == [50, 0, 10, 10]
    window = hann2d(16)
    assert window.shape == (1, 1, 16, 16) and float(window.max()) < 1 and torch.allclose(window, window.flip(-1))


def _fused_tiny(**attach_options):
    torch.manual_seed(0)
    net = fa.trackers.create("ostrack_tiny")
    side = fa.side_branches.create("trans2seg_tiny")
    adapter = fa.FeatureFusionAdapter.for_tracker("ostrack_tiny", side, d_model=16, num_layers=1, nhead=2,
                                                  dim_feedforward=32, projection_dim=32)  # fmt: skip
    return fa.attach(net, adapter, side, tracker="ostrack_tiny", **attach_options)


def _run(tracker, frames, box):
    tracker.initialize(frames[0], box)
    return [tracker.track(frame) for frame in frames[1:]]


def test_fused_tracker_runs_the_adapter_and_disabled_is_bit_identical():
    fused = _fused_tiny()
    assert fused.adapter.config.out_norm == "none"  # LayerNorm'd tokens: no fixed-scale l2 norm
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(4)]
    box = [50, 30, 24, 20]
    seen = []
    fused.side[0].register_forward_hook(lambda m, args, out: seen.append(tuple(args[0].shape)))
    with fused.disabled():
        disabled = _run(fused.online_tracker(), frames, box)
    assert not seen
    fused_results = _run(fused.online_tracker(), frames, box)
    assert seen == [(1, 3, 128, 128)] * 3  # the side branch sees the search crops only
    assert fused_results != disabled
    plain = _run(OSTrackTracker(fused.detach()), frames, box)
    assert disabled == plain
    with pytest.raises(fa.FusionAdapterError, match="box width and height must be positive"):
        OSTrackTracker(fa.trackers.create("ostrack_tiny")).initialize(frames[0], [5, 5, 0, 4])
    with pytest.raises(TypeError, match="unknown OSTrack tracker parameter"):
        OSTrackTracker(fa.trackers.create("ostrack_tiny"), search_area_scale=5)


def test_whole_tracker_in_bf16_and_the_runner_write_boxes_and_confidences(synthetic_tiny, tmp_path):
    fused = _fused_tiny(precision="bf16", autocast_tracker=True)
    tracker = fused.online_tracker()
    assert tracker.provenance["tracker_precision"] == "bfloat16"
    sequence = fa.data.load_totb(synthetic_tiny)["Beaker_1"]
    summary = fa.eval.run_tracker(tracker, [sequence], tmp_path / "ostrack", progress=False)
    assert summary.tracked == ["Beaker_1"] and summary.frames == len(sequence)
    boxes = read_results(tmp_path / "ostrack" / "Beaker_1.txt")
    assert boxes.shape == (len(sequence), 4) and (boxes[:, 2:] > 0).all()
    confidences = np.loadtxt(tmp_path / "ostrack" / "Beaker_1_confidence.txt")
    assert confidences[0] == 1.0 and ((confidences[1:] > 0) & (confidences[1:] < 1)).all()


def test_the_got10k_toolkit_wrapper_runs_the_fused_tracker_and_keeps_its_confidence():
    pytest.importorskip("got10k")
    from PIL import Image

    from fusion_adapter.integrations import got10k as fa_got10k

    fused = _fused_tiny().eval()
    tracker = fa_got10k.tracker(fused)
    assert tracker.name == "ostrack_tiny-fused"
    rng = np.random.default_rng(1)
    frames = [Image.fromarray(rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)) for _ in range(3)]
    tracker.init(frames[0], np.array([50, 30, 24, 20]))
    for frame in frames[1:]:
        box = tracker.update(frame)
        assert box.shape == (4,) and (box[2:] >= 10).all() and 0 < tracker.last_score < 1
