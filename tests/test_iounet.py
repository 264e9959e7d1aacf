"""ATOM's IoU-Net: pytracking state-dict layout, numerical parity with pytracking, differentiability in the boxes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from fusion_adapter.nn.iounet import AtomIoUNet, LinearBlock

DATA = Path(__file__).resolve().parent / "data"
PARITY = DATA / "atom_iounet_small_parity.safetensors"


@pytest.mark.parametrize(("name", "input_dim"), [("dimp50", (512, 1024)), ("dimp18", (128, 256)), ("atom", (128, 256))])
def test_full_size_state_dict_matches_pytracking(name, input_dim):
    shapes = json.loads((DATA / "pytracking_state_dict_shapes.json").read_text())[name]
    prefix = "bb_regressor."
    expected = {k[len(prefix):]: tuple(s) for k, s in shapes.items() if k.startswith(prefix)}
    net = AtomIoUNet(input_dim=input_dim, pred_input_dim=(256, 256), pred_inter_dim=(256, 256))
    got = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert got == expected


def _parity_net(tensors: dict[str, torch.Tensor], meta: dict[str, str]) -> AtomIoUNet:
    config = json.loads(meta["config"])
    net = AtomIoUNet(config["input_dim"], config["pred_input_dim"], config["pred_inter_dim"])
    prefix = "state_dict."
    net.load_state_dict({k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}, strict=True)
    return net.eval()


def test_numerical_parity_with_pytracking():
    with safe_open(str(PARITY), "pt") as f:
        meta = f.metadata()
    assert meta["call"].startswith("net([input.feat1_3, input.feat1_4], [input.feat2_3, input.feat2_4]")
    t = load_file(str(PARITY))
    net = _parity_net(t, meta)
    pooled: dict[str, torch.Tensor] = {}
    for level in ("3r", "4r", "3t", "4t"):
        getattr(net, f"prroi_pool{level}").register_forward_hook(
            lambda _m, _i, out, level=level: pooled.setdefault(f"roi{level}", out)
        )
    feat1 = [t["input.feat1_3"], t["input.feat1_4"]]
    feat2 = [t["input.feat2_3"], t["input.feat2_4"]]
    n_test, n_seq, n_prop = t["input.proposals2"].shape[:3]

    def close(actual: torch.Tensor, name: str) -> None:
        torch.testing.assert_close(actual, t[f"output.{name}"], atol=1e-5, rtol=1e-5)

    with torch.no_grad():
        close(net(feat1, feat2, t["input.bb1"], t["input.proposals2"]), "iou")
        for name, value in pooled.items():
            close(value, name)
        modulation = net.get_modulation([f[:n_seq] for f in feat1], t["input.bb1"][0])
        close(modulation[0], "modulation_3")
        close(modulation[1], "modulation_4")
        iou_feat = net.get_iou_feat(feat2)
        close(iou_feat[0], "iou_feat_3")
        close(iou_feat[1], "iou_feat_4")
        repeated = [m.reshape(1, n_seq, -1).repeat(n_test, 1, 1).reshape(n_test * n_seq, -1) for m in modulation]
        proposals = t["input.proposals2"].reshape(n_test * n_seq, n_prop, 4)
        close(net.predict_iou(repeated, iou_feat, proposals), "predict_iou")
        # 5-D (frames, sequences, C, H, W) features give the same result as the flattened frame-major ones.
        feat1_5d, feat2_5d = ([f.reshape(-1, n_seq, *f.shape[-3:]) for f in feats] for feats in (feat1, feat2))
        close(net(feat1_5d, feat2_5d, t["input.bb1"], t["input.proposals2"]), "iou")


def test_predict_iou_is_differentiable_in_the_proposals():
    t = load_file(str(PARITY))
    with safe_open(str(PARITY), "pt") as f:
        net = _parity_net(t, f.metadata()).double()
    n_seq = t["input.bb1"].shape[1]
    with torch.no_grad():
        modulation = [m.double() for m in net.get_modulation(
            [t["input.feat1_3"][:n_seq].double(), t["input.feat1_4"][:n_seq].double()], t["input.bb1"][0].double()
        )]
        iou_feat = [f[:n_seq] for f in net.get_iou_feat([t["input.feat2_3"].double(), t["input.feat2_4"].double()])]
    proposals = t["input.proposals2"][0, :, :3].double().clone().requires_grad_(True)  # (n_seq, 3, 4)
    iou = net.predict_iou(modulation, iou_feat, proposals)
    iou.sum().backward()
    assert proposals.grad is not None and bool(torch.isfinite(proposals.grad).all())
    assert float(proposals.grad.abs().sum()) > 0
    torch.autograd.gradcheck(lambda p: net.predict_iou(modulation, iou_feat, p), (proposals.detach().requires_grad_(),))


def test_tracker_style_calls():
    """ATOM/DiMP trackers: one reference box, a (C,1,1) mean modulation, (1, N, 4) proposals; bad shapes rejected."""
    torch.manual_seed(0)
    net = AtomIoUNet(input_dim=(8, 16), pred_input_dim=(16, 16), pred_inter_dim=(16, 16)).eval()
    feat = [torch.randn(1, 8, 20, 20), torch.randn(1, 16, 10, 10)]
    box = torch.tensor([[50.0, 40.0, 30.0, 60.0]])
    with torch.no_grad():
        modulation = [m.mean(0) for m in net.get_modulation(feat, box)]
        iou = net.predict_iou(modulation, net.get_iou_feat(feat), box.repeat(5, 1).unsqueeze(0))
    assert iou.shape == (1, 5)
    torch.testing.assert_close(iou, iou[:, :1].expand(1, 5))
    with pytest.raises(ValueError, match="bb1"):
        net(feat, feat, box, box.view(1, 1, 1, 4))
    assert LinearBlock(4, 3, 2)(torch.randn(5, 4, 2, 2)).shape == (5, 3)
