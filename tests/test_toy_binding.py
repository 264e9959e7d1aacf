"""A tracker family that is not ToMP, registered through the public API, through the whole library.

The toy family is what a new family's author writes against the contracts of ``fusion_adapter.binding``
and ``side/base.py``: a network with a backbone and a head whose feature extractor is hooked, an
objective (heat-map regression of the target centre), an online tracker and its crop settings. It goes
through ``fa.attach``, the two-step trainer with an interruption and exact resume, the runner,
``save_adapter`` / ``load_fused`` and ONNX export, with nothing ToMP-specific in the way.
"""

from __future__ import annotations

import math
import os
import signal
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import kornia
import numpy as np
import pytest
import tomllib
import torch
from safetensors.torch import load_file
from torch import nn

import fusion_adapter as fa
from fusion_adapter.binding import check_batch, label_sigma
from fusion_adapter.nn import InstanceL2Norm
from fusion_adapter.train import TwoStepTrainer, build_fused, recipe_from_dict
from fusion_adapter.train.interrupts import TrainingInterrupted

CROP = fa.CropSettings(64, 3.0, {"train": 0.0, "test": 1.0}, {"train": 0.0, "test": 0.2})
STRIDE, FEATURES, CHANNELS = 8, 8, 16


class ToyNet(nn.Module):
    """images (B,3,64,64) -> feature_extractor (stride 8) -> head.feature_extractor (fused) -> score map."""

    def __init__(self) -> None:
        super().__init__()
        self.feature_extractor = nn.Sequential(
            nn.Conv2d(3, 12, 3, stride=2, padding=1), nn.ReLU(), nn.Conv2d(12, 24, 3, stride=4, padding=1), nn.ReLU()
        )
        self.head = nn.Module()
        self.head.feature_extractor = nn.Sequential(
            nn.Conv2d(24, CHANNELS, 3, padding=1, bias=False), InstanceL2Norm(scale=CHANNELS**-0.5)
        )
        self.head.score = nn.Conv2d(CHANNELS, 1, 3, padding=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.head.score(self.head.feature_extractor(self.feature_extractor(images)))[:, 0]


def build_toy(checkpoint: str | None = None, pretrained: bool = False) -> ToyNet:
    """The toy network, the same weights on every build (as a released tracker's are), the global RNG untouched."""
    with torch.random.fork_rng():
        torch.manual_seed(7)
        net = ToyNet().eval()
    if checkpoint is not None:
        fa.state_dict.load_state_dict_strict(net, load_file(checkpoint), "toy checkpoint")
    return net


@dataclass
class ToyObjective:
    """Regress a Gaussian at the test frame's target centre (the toy's own loss, through fa.Objective)."""

    crop: fa.CropSettings = CROP
    num_train_frames: int = 1
    num_test_frames: int = 1
    sigint_at: int = 0  # send Ctrl-C to this process at that call (tests the loop's interruption)
    calls: int = 0

    def targets(self, boxes: torch.Tensor) -> dict[str, torch.Tensor]:
        cells = (torch.arange(FEATURES, dtype=boxes.dtype, device=boxes.device) + 0.5) * STRIDE
        sigma = label_sigma(0.25, self.crop.search_area_factor, FEATURES) * STRIDE
        cx = (boxes[..., 0] + boxes[..., 2] / 2)[..., None]
        cy = (boxes[..., 1] + boxes[..., 3] / 2)[..., None]
        gx, gy = torch.exp(-0.5 * ((cells - cx) / sigma) ** 2), torch.exp(-0.5 * ((cells - cy) / sigma) ** 2)
        return {"label": gy[..., :, None] * gx[..., None, :]}

    def loss(self, net: nn.Module, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        self.calls += 1
        if self.calls == self.sigint_at:
            os.kill(os.getpid(), signal.SIGINT)
        check_batch(batch, self, self.crop.crop_size, "toy objective")
        images = batch["test_images"].flatten(0, 1)
        label = self.targets(batch["test_boxes"]).get("label").flatten(0, 1)
        scores = net(images)
        loss = torch.mean((scores - label) ** 2)
        return {"total": loss, "loss_map": loss.detach()}


class ToyTracker:
    """Follow the score peak in a crop of 3 target sizes; the box keeps its first size."""

    def __init__(self, net: nn.Module) -> None:
        self.net = net.eval()

    def _crop(self, image: np.ndarray) -> tuple[torch.Tensor, float, float, float]:
        side = CROP.search_area_factor * math.sqrt(self.size[0] * self.size[1])
        x0, y0 = self.center[0] - side / 2, self.center[1] - side / 2
        tensor = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255.0
        corners = torch.tensor([[[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side]]])
        patch = kornia.geometry.transform.crop_and_resize(tensor, corners, (CROP.crop_size, CROP.crop_size))
        return fa.IMAGENET(patch), x0, y0, side

    def initialize(self, image: np.ndarray, box: tuple[float, float, float, float]) -> None:
        x, y, w, h = (float(v) for v in box)
        self.center, self.size = (x + w / 2, y + h / 2), (w, h)

    @torch.no_grad()
    def track(self, image: np.ndarray) -> tuple[list[float], float]:
        patch, x0, y0, side = self._crop(image)
        scores = self.net(patch)[0]
        row, col = divmod(int(scores.argmax()), FEATURES)
        scale = side / CROP.crop_size
        self.center = (x0 + (col + 0.5) * STRIDE * scale, y0 + (row + 0.5) * STRIDE * scale)
        w, h = self.size
        return [self.center[0] - w / 2, self.center[1] - h / 2, w, h], float(scores.max())


def toy_side(channels: int = 6) -> nn.Module:
    """A side branch of the toy family: a strided conv declared through the 'module' wrapper."""
    torch.manual_seed(11)
    return fa.side.ModuleSideBranch(nn.Conv2d(3, channels, 8, stride=8), channels=channels, stride=8)


TOY_RECIPE = """
name = "toy-test"
seed = 3
[tracker]
name = "toy"
[side]
name = "toy_side"
[adapter]
d_model = 16
num_layers = 1
nhead = 2
dim_feedforward = 32
projection_dim = 32
[data]
max_gap = 4
num_workers = 0
[[data.datasets]]
name = "synthetic"
kind = "totb"
split = "totem-train"
[[steps]]
name = "side-only"
side_only = true
epochs = 1
samples_per_epoch = 4
batch_size = 2
lr = 1e-3
[[steps]]
name = "fused"
epochs = 2
samples_per_epoch = 4
batch_size = 2
lr = 1e-3
"""


@pytest.fixture
def toy_family():
    binding = fa.TrackerBinding(
        hook_spec=fa.HookSpec("feature_extractor", "head.feature_extractor"),
        feature_dim=CHANNELS,
        feature_stride=STRIDE,
        build_network=build_toy,
        tracker_factory=ToyTracker,
        objective=ToyObjective(),
        crop=CROP,
        normalization=fa.IMAGENET,
        feature_norm_scale=CHANNELS**-0.5,
        description="a toy family for the contract tests",
    )
    fa.register_tracker("toy", binding)
    fa.register_side_branch("toy_side", toy_side)
    yield binding
    fa.trackers.unregister("toy")
    fa.side_branches.unregister("toy_side")


def _recipe(root, **top):
    data = tomllib.loads(TOY_RECIPE)
    data.update(top)
    return recipe_from_dict(data, {"synthetic": str(root)})


def _with_objective(fused, objective):
    import dataclasses

    binding = dataclasses.replace(fused.binding, objective=objective)
    fused.detach()
    return fa.attach(fused.net, fused.adapter, list(fused.side), tracker=binding)


def test_a_new_family_goes_through_attach_training_resume_runner_checkpoints_and_export(
    toy_family, synthetic_tiny, tmp_path
):
    recipe = _recipe(synthetic_tiny)
    # attach: hooks in, frozen parts frozen, disabled() is the plain network bit for bit
    fused = build_fused(recipe)
    images = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))  # the global stream stays put
    with torch.no_grad():  # in eval mode: dropout would draw from the global stream the trainer continues
        with fused.eval().disabled():
            plain = fused(images)
        assert not torch.equal(fused(images), plain)
    assert all(not p.requires_grad for p in fused.net.parameters())

    # the trainer, straight and interrupted by Ctrl-C inside an epoch, then resumed: the same adapter
    straight = TwoStepTrainer(fused, recipe, out_dir=tmp_path / "straight", progress=False).fit()
    assert straight.steps == 6 and set(straight.final_losses) == {"loss", "loss_map"}
    stopped = _with_objective(build_fused(recipe), ToyObjective(sigint_at=4))
    with pytest.raises(TrainingInterrupted):
        TwoStepTrainer(stopped, recipe, out_dir=tmp_path / "resumed", progress=False).fit()
    resumed = TwoStepTrainer(build_fused(recipe), recipe, out_dir=tmp_path / "resumed", progress=False).fit(resume=True)
    a = load_file(tmp_path / "straight" / "adapter" / "adapter.safetensors")
    b = load_file(tmp_path / "resumed" / "adapter" / "adapter.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert resumed.final_losses == straight.final_losses

    # the saved adapter rebuilds the whole fused tracker: the toy network from its binding, the side
    # branch from its registry record; the runner drives its online tracker
    loaded = fa.load_fused(straight.adapter_dir)
    info = loaded.adapter.checkpoint_info
    assert info.tracker == "toy" and info.side_name == "toy_side" and info.side_config == {}
    torch.testing.assert_close(loaded.adapter.state_dict()["query"], fused.adapter.state_dict()["query"])
    sequences = list(fa.data.load_totb(synthetic_tiny, split="classes:GlassBall"))
    summary = fa.eval.run_tracker(loaded.online_tracker(), sequences, tmp_path / "results", progress=False)
    assert summary.tracked == ["GlassBall_1"]
    boxes = np.loadtxt(tmp_path / "results" / "GlassBall_1.txt", delimiter="\t")
    assert boxes.shape == (len(sequences[0]), 4) and np.isfinite(boxes).all()
    assert loaded.hooks.fused_computed > 0  # the runner's frames went through the adapter

    # export: the adapter alone and the fused feature path, both checked in onnxruntime
    from fusion_adapter.export import FusedFeaturePath, export_fused_path_onnx, export_onnx

    export_onnx(loaded.adapter, tmp_path / "adapter.onnx", feature_size=(FEATURES, FEATURES))
    path = FusedFeaturePath.from_fused(loaded)
    export_fused_path_onnx(path, tmp_path / "fused.onnx", image_size=(64, 64))
    loaded.detach()
