"""OSTrack's code base: ``fused(self.network, adapter_dir)`` puts a saved adapter into the ``OSTrack`` module of a
checkout, and OSTrack's tracker runs it unchanged; disabled, its boxes are the plain network's bit for bit.

OSTrack is not on PyPI, so the tests run on stand-ins written from its published interfaces: the ``OSTrack`` module
(``backbone`` called as ``backbone(z=..., x=..., ce_template_mask=..., ce_keep_rate=..., return_last_attn=...)``
returning ``(tokens, aux_dict)``, ``forward_head`` on the last ``feat_len_s`` tokens, ``box_head.cal_bbox``) and the
calls of ``lib/test/tracker/ostrack.py`` (``self.network.forward(template=, search=, ce_template_mask=)``, a Hann
window on ``score_map``, ``self.network.box_head.cal_bbox``, the box mapped back around the previous centre). Crops
are the whole frame resized, since only the calls matter here.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import fusion_adapter as fa
from fusion_adapter.integrations import ostrack as fa_ostrack
from fusion_adapter.trackers.ostrack.tracker import hann2d

MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


class OSTrack(nn.Module):
    """lib/models/ostrack/ostrack.py's OSTrack: a class foreign to the library around a backbone and a centre head."""

    def __init__(self, transformer: nn.Module, box_head: nn.Module) -> None:
        super().__init__()
        self.backbone = transformer
        self.box_head = box_head
        self.feat_sz_s = int(box_head.feat_sz)
        self.feat_len_s = int(box_head.feat_sz**2)

    def forward(self, template, search, ce_template_mask=None, ce_keep_rate=None, return_last_attn=False):
        x, aux_dict = self.backbone(z=template, x=search, ce_template_mask=ce_template_mask,
                                    ce_keep_rate=ce_keep_rate, return_last_attn=return_last_attn)  # fmt: skip
        out = self.forward_head(x, None)
        out.update(aux_dict)
        out["backbone_feat"] = x
        return out

    def forward_head(self, cat_feature, gt_score_map=None):
        enc_opt = cat_feature[:, -self.feat_len_s :]
        opt = (enc_opt.unsqueeze(-1)).permute((0, 3, 2, 1)).contiguous()
        bs, nq, c, hw = opt.size()
        opt_feat = opt.view(-1, c, self.feat_sz_s, self.feat_sz_s)
        score_map_ctr, bbox, size_map, offset_map = self.box_head(opt_feat, gt_score_map)
        return {"pred_boxes": bbox.view(bs, nq, 4), "score_map": score_map_ctr, "size_map": size_map,
                "offset_map": offset_map}  # fmt: skip


class OSTrackTrackerStandIn:
    """The calls of lib/test/tracker/ostrack.py (template once, never updated; CTR_POINT mask with CE)."""

    def __init__(self, network: nn.Module, template_size: int, search_size: int) -> None:
        self.network = network
        self.network.eval()
        self.template_size, self.search_size = template_size, search_size
        self.output_window = hann2d(search_size // 16)

    def _process(self, image: np.ndarray, size: int) -> torch.Tensor:
        tensor = torch.tensor(image).float().permute(2, 0, 1).unsqueeze(0)
        return ((F.interpolate(tensor, size=(size, size), mode="bilinear") / 255.0) - MEAN) / STD

    def initialize(self, image: np.ndarray, box: list[float]) -> None:
        self.z = self._process(image, self.template_size)
        side = self.template_size // 16
        mask = torch.zeros(1, side, side)
        mask[:, (side - 1) // 2, (side - 1) // 2] = 1
        self.box_mask_z = mask.flatten(1).to(torch.bool)
        self.state = box

    def track(self, image: np.ndarray) -> list[float]:
        height, width = image.shape[:2]
        with torch.no_grad():
            out = self.network.forward(template=self.z, search=self._process(image, self.search_size),
                                       ce_template_mask=self.box_mask_z)  # fmt: skip
        response = self.output_window * out["score_map"]
        pred = self.network.box_head.cal_bbox(response, out["size_map"], out["offset_map"]).view(-1, 4).mean(0)
        cx, cy, w, h = (pred * torch.tensor([width, height, width, height])).tolist()
        self.state = [cx - 0.5 * w, cy - 0.5 * h, w, h]
        return self.state


@pytest.fixture
def adapter_dir(tmp_path):
    torch.manual_seed(0)
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    adapter = fa.FeatureFusionAdapter.for_tracker("ostrack_tiny", side, d_model=16, num_layers=1, nhead=2,
                                                  dim_feedforward=32, projection_dim=32)  # fmt: skip
    return fa.save_adapter(tmp_path / "adapter", adapter, tracker="ostrack_tiny", side=side)


def _checkout_network(seed: int = 0) -> OSTrack:
    torch.manual_seed(seed)
    library = fa.trackers.create("ostrack_tiny")
    return OSTrack(library.backbone, library.box_head).eval()


def _track(tracker: OSTrackTrackerStandIn, frames: list[np.ndarray]) -> list[list[float]]:
    tracker.initialize(frames[0], [40.0, 30.0, 30.0, 24.0])
    return [tracker.track(frame) for frame in frames[1:]]


def test_fused_ostrack_network_runs_in_ostracks_tracker_and_disabled_is_bit_identical(adapter_dir):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(4)]
    plain = _track(OSTrackTrackerStandIn(_checkout_network(), 64, 128), frames)

    network = _checkout_network()
    model = fa_ostrack.fused(network, adapter_dir)
    assert model.net is network and not model.adapter.training and model.tracker_name == "ostrack_tiny"
    tracker = OSTrackTrackerStandIn(model, 64, 128)
    fused_boxes = _track(tracker, frames)
    assert fused_boxes != plain and all(np.isfinite(box).all() for box in fused_boxes)
    with model.disabled():
        assert _track(tracker, frames) == plain

    # the same fused features as the library's own network fused by fa.load_fused
    torch.manual_seed(0)
    library = fa.load_fused(adapter_dir, net=fa.trackers.create("ostrack_tiny")).eval()  # the same weights
    z, x = torch.randn(1, 3, 64, 64), torch.randn(1, 3, 128, 128)
    with torch.no_grad():
        ours = model(template=z, search=x)["backbone_feat"]
        theirs = library(template=z, search=x)["backbone_feat"]
    assert torch.equal(ours, theirs)
    assert model.detach() is network and not network.backbone._forward_hooks


def test_fused_refuses_what_is_not_ostracks_network(adapter_dir):
    with pytest.raises(fa.FusionAdapterError, match=r"OSTrack's network \(a module with .backbone and .box_head"):
        fa_ostrack.fused(nn.Linear(2, 2), adapter_dir)
    with pytest.raises(FileNotFoundError):
        fa_ostrack.fused(_checkout_network(), adapter_dir.parent / "missing")
