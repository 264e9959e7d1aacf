"""Second-sensor input: stacked RGB + aux crops reach the side branches, the backbone sees only the RGB."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from torch import nn

import fusion_adapter as fa
from fusion_adapter.binding import IMAGENET
from fusion_adapter.data.processing import TripletCollate
from fusion_adapter.errors import ContractError, FusionAdapterError
from fusion_adapter.export import FusedFeaturePath
from fusion_adapter.registry import resolve_binding
from fusion_adapter.side.base import aux_channels_of, run_sides
from fusion_adapter.trackers.common.frames import frame_to_tensor
from fusion_adapter.trackers.common.patches import sample_patch
from tests.tiny_models import TINY_SPEC, TinySide, TinyTracker, tiny_adapter


class RecordingBranch(fa.side.SideBranch):
    """Reads ``side_input`` and keeps every tensor it was given (after its preprocessing: here none)."""

    def __init__(self, side_input: str = "aux", aux_channels: int = 1, channels: int = 6) -> None:
        super().__init__([fa.side.FeatureInfo(channels, 4)], side_input=side_input, aux_channels=aux_channels)
        width = {"rgb": 3, "aux": aux_channels, "both": 3 + aux_channels}[side_input]
        self.conv = nn.Conv2d(width, channels, 3, stride=4, padding=1)
        self.seen: list[torch.Tensor] = []
        self.freeze()

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        self.seen.append(images.detach().clone())
        return torch.tanh(self.conv(images))


def _stacked_frames(count: int = 5, size: tuple[int, int] = (96, 128), channels: int = 1, seed: int = 0):
    rng = np.random.default_rng(seed)
    rgb = [rng.integers(0, 256, (*size, 3), dtype=np.uint8) for _ in range(count)]
    aux = [rng.integers(0, 256, (*size, channels), dtype=np.uint8) for _ in range(count)]
    return rgb, [np.concatenate([f, a], 2) for f, a in zip(rgb, aux)]


def _track(tracker, frames, box):
    tracker.initialize(frames[0], box)
    return [tracker.track(frame)[0] for frame in frames[1:]]


@pytest.mark.parametrize("name", ["tomp_tiny", "dimp_tiny", "atom_tiny"])
def test_disabled_adapter_tracks_stacked_frames_exactly_like_the_rgb_frames(name):
    torch.manual_seed(0)
    net = fa.trackers.create(name, pretrained=True)
    side = RecordingBranch("aux", 1, channels=8)
    fused = fa.attach(net, fa.FeatureFusionAdapter.for_tracker(name, side), side, tracker=name)
    rgb, stacked = _stacked_frames(count=4)
    box = [50, 30, 28, 22]
    with fused.disabled():
        disabled = _track(fused.online_tracker(), stacked, box)
    assert not side.seen  # disabled: the branch never ran
    fused_boxes = _track(fused.online_tracker(), stacked, box)
    assert side.seen and all(seen.shape[1] == 1 for seen in side.seen)
    plain = fused.detach()
    assert disabled == _track(resolve_binding(name).tracker_factory(plain), rgb, box)
    assert len(fused_boxes) == len(disabled)


def test_the_branch_sees_the_aux_channel_cropped_like_the_rgb():
    """Depth equal to the red channel: the aux crop the branch reads is the red channel of the RGB crop."""
    torch.manual_seed(0)
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    side = RecordingBranch("both", 1, channels=8)
    fused = fa.attach(net, fa.FeatureFusionAdapter.for_tracker("tomp_tiny", side), side, tracker="tomp_tiny")
    rgb, _ = _stacked_frames(count=3)
    stacked = [np.concatenate([f, f[:, :, :1]], 2) for f in rgb]
    _track(fused.online_tracker(), stacked, [50, 30, 28, 22])
    for seen in side.seen:
        red = seen[:, :1] * IMAGENET.std[0] + IMAGENET.mean[0]
        torch.testing.assert_close(seen[:, 3:], red, atol=2e-6, rtol=0)
        assert float(seen[:, 3:].max()) <= 1.0  # aux channels arrive as uint8 / 255, not normalised


def test_cropping_all_channels_together_equals_cropping_each_alone():
    rgb, stacked = _stacked_frames(count=1, channels=3)
    image = frame_to_tensor(stacked[0], "cpu", aux_channels=3)
    center = torch.tensor([61.3, 40.7], dtype=torch.float64)
    together = sample_patch(image, center, (80.0, 80.0), 64).image
    alone = sample_patch(image[:, 3:], center, (80.0, 80.0), 64).image
    assert torch.equal(together[:, 3:], alone)
    assert torch.equal(together[:, :3], sample_patch(frame_to_tensor(rgb[0], "cpu"), center, (80.0, 80.0), 64).image)


def test_trackers_refuse_frames_without_the_aux_channels_their_branches_read():
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    side = RecordingBranch("aux", 1, channels=8)
    fused = fa.attach(net, fa.FeatureFusionAdapter.for_tracker("tomp_tiny", side), side, tracker="tomp_tiny")
    tracker = fused.online_tracker()
    assert tracker.aux_channels == 1
    rgb, _ = _stacked_frames(count=1)
    with pytest.raises(FusionAdapterError, match=r"stacked HxWx4.*second-sensor reader"):
        tracker.initialize(rgb[0], [50, 30, 28, 22])
    with pytest.raises(FusionAdapterError, match="HxWx3 RGB"):
        frame_to_tensor(np.zeros((8, 8, 5), np.uint8), "cpu")


def test_pytracking_style_network_handed_stacked_images_keeps_its_memory_pairing():
    """A user's network (pytracking layout) called with (B, 3 + C, H, W): the backbone gets RGB only, memory
    features re-run later in other batches keep the side features of their own frames' aux channels."""
    torch.manual_seed(1)
    net, side = TinyTracker(), RecordingBranch("aux", 2)
    fused = fa.attach(net, tiny_adapter(), side, spec=TINY_SPEC).eval()
    seen_by_backbone = []
    handle = net.feature_extractor.conv1.register_forward_pre_hook(lambda m, a: seen_by_backbone.append(a[0].shape))
    frames = [torch.rand(1, 5, 32, 32) for _ in range(4)]

    def expected(frame):
        with torch.no_grad(), fused.disabled():
            main = net.head.feature_extractor(net.feature_extractor(frame[:, :3])["layer3"])
            return fused.adapter(main, [side(frame[:, 3:])])

    memory = []
    with torch.no_grad():
        for frame in frames:
            backbone = net.feature_extractor(frame)["layer3"]
            torch.testing.assert_close(net.head.feature_extractor(backbone), expected(frame))
            memory.append(backbone)
        replay = net.head.feature_extractor(torch.cat([m.clone() for m in reversed(memory)]))
    torch.testing.assert_close(replay, torch.cat([expected(f) for f in reversed(frames)]))
    assert all(shape[1] == 3 for shape in seen_by_backbone)
    handle.remove()
    with pytest.raises(ContractError, match="4 channels.*2 aux channel"), torch.no_grad():
        net.feature_extractor(torch.rand(1, 4, 32, 32))
    with pytest.raises(ContractError, match="reads 2 aux channel.*no aux channels"), torch.no_grad():
        net.feature_extractor(torch.rand(1, 3, 32, 32))
    fused.detach()


def test_one_rgb_crop_with_two_depth_crops_fuses_each_with_its_own_depth():
    """Regression: cached fused results were keyed by the backbone features (RGB) alone, so a second depth crop
    of the same RGB crop got the first one's fused features back in eval mode."""
    torch.manual_seed(5)
    net, side = TinyTracker(), RecordingBranch("aux", 1)
    fused = fa.attach(net, tiny_adapter(), side, spec=TINY_SPEC).eval()
    rgb = torch.rand(1, 3, 32, 32)
    near, far = torch.zeros(1, 1, 32, 32), torch.ones(1, 1, 32, 32)
    with torch.no_grad():
        outputs = [net(torch.cat([rgb, depth], 1)) for depth in (near, far, near)]
        with fused.disabled():
            main = net.head.feature_extractor(net.feature_extractor(rgb)["layer3"])
        expected = [fused.adapter(main, [side(depth)]) for depth in (near, far)]
    assert not torch.equal(outputs[0], outputs[1]) and torch.equal(outputs[0], outputs[2])
    for output, depth_expected in zip(outputs[:2], expected):
        torch.testing.assert_close(output, net.head.classifier(depth_expected))
    fused.detach()


def test_branches_declare_what_they_read_and_must_agree_on_the_aux_channels():
    assert fa.side.side_input_of(TinySide()) == ("rgb", 0)
    with pytest.raises(FusionAdapterError, match="side_input must be one of"):
        RecordingBranch("depth", 1)
    with pytest.raises(FusionAdapterError, match="reads aux channels"):
        RecordingBranch("aux", 0)
    with pytest.raises(FusionAdapterError, match="aux_mean needs one value or one per aux channel"):
        fa.side_branches.create("module", module=nn.Identity(), channels=2, stride=1, side_input="aux",
                                aux_channels=2, aux_mean=(0.1, 0.2, 0.3))
    with pytest.raises(ContractError, match="different numbers of aux channels"):
        aux_channels_of([RecordingBranch("aux", 1), RecordingBranch("both", 3)])
    assert aux_channels_of([TinySide(), RecordingBranch("both", 3)]) == 3
    images, aux = torch.rand(2, 3, 16, 16), torch.rand(2, 3, 16, 16)
    both = RecordingBranch("both", 3)
    run_sides([TinySide(), both], images, aux)
    assert torch.equal(both.seen[-1], torch.cat([images, aux], 1))


def test_side_branch_normalises_its_aux_channels_its_own_way():
    branch = fa.side_branches.create("module", module=nn.Identity(), channels=4, stride=1, side_input="both",
                                     aux_channels=1, aux_mean=0.5, aux_std=0.25, mean=(0.0,) * 3, std=(1.0,) * 3)
    rgb01 = torch.rand(1, 3, 4, 4)
    aux = torch.rand(1, 1, 4, 4)
    out = branch(torch.cat([IMAGENET(rgb01), aux], 1))
    torch.testing.assert_close(out[:, :3], rgb01)
    torch.testing.assert_close(out[:, 3:], (aux - 0.5) / 0.25)
    with pytest.raises(FusionAdapterError, match=r"expects \(B, 4, H, W\)"):
        branch(torch.rand(1, 3, 4, 4))


def test_training_crops_carry_the_aux_channels_untouched_by_colour_jitter():
    rng = np.random.default_rng(0)
    region = rng.integers(0, 256, (40, 40, 4), dtype=np.uint8)
    item = {
        "regions": [region, region], "affines": np.tile(np.array([[1.0, 0, 0], [0, 1.0, 0]]), (2, 1, 1)),
        "boxes": np.array([[5.0, 5, 10, 10], [5, 5, 10, 10]]), "num_train": 1, "flip": True, "gray": True,
        "brightness": np.array([1.5, 0.5]), "saturation": np.array([1.0, 1.0]), "blur_sigma": np.zeros(2),
        "meta": {},
    }
    batch = TripletCollate(32, IMAGENET)([item])
    assert batch["train_images"].shape == (1, 1, 4, 32, 32)
    aux = torch.from_numpy(region[:32, :32, 3]).float().div(255).flip(-1)
    torch.testing.assert_close(batch["train_images"][0, 0, 3], aux)
    torch.testing.assert_close(batch["test_images"][0, 0, 3], aux)
    rgb = batch["train_images"][0, 0, :3] * torch.tensor(IMAGENET.std).view(3, 1, 1) + torch.tensor(
        IMAGENET.mean).view(3, 1, 1)
    torch.testing.assert_close(rgb[0], rgb[1], atol=1e-5, rtol=0)  # grayscale touched the RGB channels


def test_exported_fused_path_splits_stacked_images_like_the_hooks():
    torch.manual_seed(2)
    net, side = TinyTracker(), RecordingBranch("aux", 1)
    fused = fa.attach(net, tiny_adapter(), side, spec=TINY_SPEC).eval()
    stacked = torch.rand(2, 4, 32, 32)
    with torch.no_grad():
        hooked = net.head.feature_extractor(net.feature_extractor(stacked)["layer3"])
        path = FusedFeaturePath.from_fused(fused, backbone_key="layer3").eval()
        torch.testing.assert_close(path(stacked), hooked)
    fused.detach()


def _write_depthtrack(root, name: str = "Cup_1", frames: int = 4):
    """A DepthTrack-layout sequence: colour JPEGs, 16-bit depth PNGs (a near square on a far plane)."""
    import cv2

    folder = root / name
    (folder / "color").mkdir(parents=True)
    (folder / "depth").mkdir()
    rng = np.random.default_rng(4)
    for i in range(frames):
        cv2.imwrite(str(folder / "color" / f"{i + 1:08d}.jpg"), rng.integers(0, 256, (72, 96, 3), dtype=np.uint8))
        depth = np.full((72, 96), 4000, np.uint16)
        depth[20 + i : 44 + i, 30:60] = 1200
        cv2.imwrite(str(folder / "depth" / f"{i + 1:08d}.png"), depth)
    (folder / "groundtruth.txt").write_text("".join(f"30,{20 + i},30,24\n" for i in range(frames)))
    return root


def test_the_runner_gives_each_tracker_the_channels_it_reads(tmp_path):
    dataset = fa.data.load_depthtrack(_write_depthtrack(tmp_path / "rgbd"))
    frozen = fa.trackers.create_tracker("tomp_tiny", pretrained=True)
    fa.eval.run_tracker(frozen, list(dataset), tmp_path / "frozen", progress=False)
    rgb_only = [dataclasses.replace(dataset[0], meta={})]  # a sequence that says it carries no aux channels
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    side = RecordingBranch("aux", 1, channels=8)
    fused = fa.attach(net, fa.FeatureFusionAdapter.for_tracker("tomp_tiny", side), side, tracker="tomp_tiny")
    fa.eval.run_tracker(fused.online_tracker(), list(dataset), tmp_path / "fused", progress=False)
    assert side.seen and (tmp_path / "fused" / "Cup_1_confidence.txt").is_file()
    with pytest.raises(fa.data.DatasetError, match="read 1 aux channel.*carries none"):
        fa.eval.run_tracker(fused.online_tracker(), rgb_only, tmp_path / "rgb", progress=False)
    frozen_boxes = np.loadtxt(tmp_path / "frozen" / "Cup_1.txt")
    assert frozen_boxes.shape == (4, 4)
    record = json.loads((tmp_path / "fused" / "Cup_1_record.json").read_text())
    assert record["aux"] == dataset[0].meta["aux"] and record["aux"]["modality"] == "depth"


def test_track_and_eval_commands_read_second_sensor_benchmarks_with_splits_and_forms(tmp_path, capsys):
    from fusion_adapter.cli import main

    root = _write_depthtrack(tmp_path / "rgbd")
    _write_depthtrack(root, "Camo_1")
    common = ["--dataset", "depthtrack", "--dataset-root", str(root), "--split", "names:Camo*"]
    assert main(["track", "--tracker", "tomp_tiny", *common, "--depth-form", "jet", "--out",
                 str(tmp_path / "frozen")]) == 0
    assert sorted(p.name for p in (tmp_path / "frozen").glob("*.txt")) == ["Camo_1.txt", "Camo_1_confidence.txt",
                                                                          "Camo_1_time.txt"]
    record = json.loads((tmp_path / "frozen" / "Camo_1_record.json").read_text())
    assert record["aux"]["preprocessing"]["form"] == "jet" and record["aux"]["channels"] == 3
    assert main(["eval", *common, "--results", f"frozen={tmp_path / 'frozen'}", "--metric", "longterm"]) == 0
    assert "F-score" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["eval", "--dataset", "totb", "--dataset-root", str(root), "--depth-form", "jet", "--results", "a=b"])
    assert "--depth-form is for depthtrack and vot-rgbd, not totb" in capsys.readouterr().err


def test_an_infrared_sequence_feeds_a_depth_resnet_as_its_aux_channel(tmp_path):
    """RGB-T works through the same contract: LasHeR's infrared channel reaches an aux branch."""
    import cv2

    folder = tmp_path / "lasher" / "walker"
    (folder / "visible").mkdir(parents=True)
    (folder / "infrared").mkdir()
    rng = np.random.default_rng(2)
    for i in range(3):
        cv2.imwrite(str(folder / "visible" / f"v{i:06d}.jpg"), rng.integers(0, 256, (72, 96, 3), dtype=np.uint8))
        cv2.imwrite(str(folder / "infrared" / f"i{i:06d}.jpg"), np.full((72, 96), 60 + 50 * i, np.uint8))
    (folder / "init.txt").write_text("30,20,30,24\n" * 3)
    dataset = fa.data.load_lasher(tmp_path / "lasher")
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    thermal = fa.side_branches.create("depth_tiny", pretrained=True)  # any aux branch of one channel
    fused = fa.attach(net, fa.FeatureFusionAdapter.for_tracker("tomp_tiny", thermal), thermal, tracker="tomp_tiny")
    seen = []
    handle = thermal.register_forward_pre_hook(lambda module, args: seen.append(args[0].detach().clone()))
    tracker = fused.online_tracker()
    tracker.sensor = None  # a depth branch on infrared: the modality check is told it is meant
    fa.eval.run_tracker(tracker, list(dataset), tmp_path / "fused", progress=False)
    handle.remove()
    assert seen and all(crop.shape[1] == 1 for crop in seen)
    assert abs(float(seen[-1].mean()) - 160 / 255) < 0.02  # the last frame's infrared, as uint8 / 255
    fused.detach()
