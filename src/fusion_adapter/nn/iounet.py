"""ATOM's IoU predictor (Danelljan et al., "ATOM: Accurate Tracking by Overlap Maximization", CVPR 2019).

It is the ``bb_regressor`` of pytracking's ATOMnet and DiMPnet; module and parameter names follow pytracking's
``AtomIoUNet`` so that their checkpoints load with ``strict=True``. Two backbone levels are used (block 3 at stride 8
and block 4 at stride 16). The reference branch (``*_r``) pools the target box of a train frame into one modulation
vector per level; the test branch (``*_t``) turns the test-frame features into IoU features, which are multiplied
channel-wise by the modulation, pooled over each proposal and mapped to one predicted IoU per proposal::

    conv3_1r, conv3_1t, conv3_2t, conv4_1r, conv4_1t, conv4_2t, fc3_1r, fc34_3r, fc34_4r   conv + BN + ReLU blocks
    prroi_pool3r (3x3, 1/8), prroi_pool4r (1x1, 1/16), prroi_pool3t (5x5, 1/8), prroi_pool4t (3x3, 1/16)
    fc3_rt, fc4_rt                                                                         LinearBlock
    iou_predictor                                                                          Linear(inter0 + inter1, 1)

Boxes are ``(x, y, w, h)`` in crop pixels. ``predict_iou`` is differentiable with respect to the proposals, which
the trackers use to refine boxes by gradient ascent on the predicted IoU.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from ..errors import FusionAdapterError
from .prroi_pool import PrRoIPool2D

__all__ = ["AtomIoUNet", "LinearBlock", "conv_bn_relu"]


def conv_bn_relu(
    in_planes: int, out_planes: int, kernel_size: int = 3, stride: int = 1, padding: int = 1, dilation: int = 1
) -> nn.Sequential:
    """Conv2d (with bias) + BatchNorm2d + ReLU, keys ``0.*`` / ``1.*``: the IoU-Net's convolution block."""
    return nn.Sequential(
        nn.Conv2d(
            in_planes, out_planes, kernel_size, stride=stride, padding=padding, dilation=dilation, bias=True
        ),
        nn.BatchNorm2d(out_planes),
        nn.ReLU(inplace=True),
    )


class LinearBlock(nn.Module):
    """Linear over a flattened (C, sz, sz) map, then BatchNorm2d on it as (N, out, 1, 1), then ReLU -> (N, out)."""

    def __init__(
        self, in_planes: int, out_planes: int, input_sz: int, bias: bool = True, batch_norm: bool = True,
        relu: bool = True,
    ) -> None:
        super().__init__()
        self.linear = nn.Linear(in_planes * input_sz * input_sz, out_planes, bias=bias)
        self.bn = nn.BatchNorm2d(out_planes) if batch_norm else None
        self.relu = nn.ReLU(inplace=True) if relu else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, sz, sz) -> (N, out_planes)."""
        x = self.linear(x.reshape(x.shape[0], -1))
        if self.bn is not None:
            x = self.bn(x.reshape(x.shape[0], x.shape[1], 1, 1))
        if self.relu is not None:
            x = self.relu(x)
        return x.reshape(x.shape[0], -1)


def _xywh_rois(boxes: torch.Tensor) -> torch.Tensor:
    """Boxes (B, 4) or (B, P, 4) as x, y, w, h -> PrRoIPool rows [b, x1, y1, x2, y2], b-major (row b*P + p)."""
    if boxes.dim() == 2:
        boxes = boxes.unsqueeze(1)
    batch, per_batch = boxes.shape[:2]
    xyxy = torch.cat((boxes[..., :2], boxes[..., :2] + boxes[..., 2:4]), dim=-1)
    index = torch.arange(batch, dtype=xyxy.dtype, device=xyxy.device).view(batch, 1, 1).expand(batch, per_batch, 1)
    return torch.cat((index, xyxy), dim=-1).reshape(-1, 5)


class AtomIoUNet(nn.Module):
    """The IoU-Net: predicts the IoU of proposal boxes in test frames with the target given in a train frame.

    ``input_dim`` are the channels of the two backbone levels (stride 8, stride 16): (128, 256) for ResNet-18
    (ATOM, DiMP-18), (512, 1024) for ResNet-50 (DiMP-50). The internal widths 128/256 are fixed, as in pytracking.
    """

    def __init__(
        self,
        input_dim: Sequence[int] = (128, 256),
        pred_input_dim: Sequence[int] = (256, 256),
        pred_inter_dim: Sequence[int] = (256, 256),
    ) -> None:
        super().__init__()
        self.input_dim = tuple(input_dim)
        self.pred_input_dim = tuple(pred_input_dim)
        self.pred_inter_dim = tuple(pred_inter_dim)
        # Reference (train-frame) branch of block 3 and the test branch of block 3.
        self.conv3_1r = conv_bn_relu(input_dim[0], 128)
        self.conv3_1t = conv_bn_relu(input_dim[0], 256)
        self.conv3_2t = conv_bn_relu(256, pred_input_dim[0])
        self.prroi_pool3r = PrRoIPool2D(3, 3, 1 / 8)
        self.prroi_pool3t = PrRoIPool2D(5, 5, 1 / 8)
        self.fc3_1r = conv_bn_relu(128, 256, kernel_size=3, padding=0)
        # Block 4.
        self.conv4_1r = conv_bn_relu(input_dim[1], 256)
        self.conv4_1t = conv_bn_relu(input_dim[1], 256)
        self.conv4_2t = conv_bn_relu(256, pred_input_dim[1])
        self.prroi_pool4r = PrRoIPool2D(1, 1, 1 / 16)
        self.prroi_pool4t = PrRoIPool2D(3, 3, 1 / 16)
        # Modulation vectors from the concatenated reference features of both blocks.
        self.fc34_3r = conv_bn_relu(256 + 256, pred_input_dim[0], kernel_size=1, padding=0)
        self.fc34_4r = conv_bn_relu(256 + 256, pred_input_dim[1], kernel_size=1, padding=0)
        # IoU head.
        self.fc3_rt = LinearBlock(pred_input_dim[0], pred_inter_dim[0], 5)
        self.fc4_rt = LinearBlock(pred_input_dim[1], pred_inter_dim[1], 3)
        self.iou_predictor = nn.Linear(pred_inter_dim[0] + pred_inter_dim[1], 1, bias=True)
        self._init_weights()

    def _init_weights(self) -> None:
        # pytracking's init: Kaiming-normal (fan_in) weights, zero biases; BN weights U(0, 1) (the PyTorch <= 1.1
        # default its checkpoints were trained from), BN biases zero.
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
                nn.init.kaiming_normal_(m.weight, mode="fan_in")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(
        self,
        feat1: Sequence[torch.Tensor],
        feat2: Sequence[torch.Tensor],
        bb1: torch.Tensor,
        proposals2: torch.Tensor,
    ) -> torch.Tensor:
        """Training pass: IoUs (n_test, n_seq, n_prop) of ``proposals2`` given the target ``bb1`` of train frame 0.

        feat1/feat2: [block3, block4] features, (frames*seqs, C, H, W) frame-major or (frames, seqs, C, H, W);
        bb1: (n_train, n_seq, 4); proposals2: (n_test, n_seq, n_prop, 4); boxes x, y, w, h in crop pixels.
        """
        if bb1.dim() != 3:
            raise FusionAdapterError(f"bb1 must be (frames, sequences, 4), got {tuple(bb1.shape)}")
        if proposals2.dim() != 4:
            raise FusionAdapterError(
                f"proposals2 must be (frames, sequences, proposals, 4), got {tuple(proposals2.shape)}"
            )
        num_images, num_sequences = proposals2.shape[:2]
        # Only the first train frame provides the reference.
        feat1 = [f[0] if f.dim() == 5 else f.reshape(-1, num_sequences, *f.shape[-3:])[0] for f in feat1]
        modulation = self.get_modulation(feat1, bb1[0])
        iou_feat = self.get_iou_feat(feat2)
        modulation = [
            m.reshape(1, num_sequences, -1).repeat(num_images, 1, 1).reshape(num_images * num_sequences, -1)
            for m in modulation
        ]
        proposals = proposals2.reshape(num_images * num_sequences, -1, 4)
        return self.predict_iou(modulation, iou_feat, proposals).reshape(num_images, num_sequences, -1)

    def get_modulation(
        self, feat: Sequence[torch.Tensor], bb: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Modulation vectors (B, pred_input_dim[l], 1, 1) of both levels from reference features and boxes (B, 4)."""
        feat3_r, feat4_r = feat
        rois = _xywh_rois(bb.reshape(-1, 4))
        roi3r = self.prroi_pool3r(self.conv3_1r(feat3_r), rois)  # (B, 128, 3, 3)
        roi4r = self.prroi_pool4r(self.conv4_1r(feat4_r), rois)  # (B, 256, 1, 1)
        fc34_r = torch.cat((self.fc3_1r(roi3r), roi4r), dim=1)  # (B, 512, 1, 1)
        return self.fc34_3r(fc34_r), self.fc34_4r(fc34_r)

    def get_iou_feat(self, feat2: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """IoU features of the test frames for both levels; 5-D inputs are flattened to (frames*seqs, C, H, W)."""
        feat3_t, feat4_t = (f.reshape(-1, *f.shape[-3:]) if f.dim() == 5 else f for f in feat2)
        return self.conv3_2t(self.conv3_1t(feat3_t)), self.conv4_2t(self.conv4_1t(feat4_t))

    def predict_iou(
        self, modulation: Sequence[torch.Tensor], feat: Sequence[torch.Tensor], proposals: torch.Tensor
    ) -> torch.Tensor:
        """IoUs (B, P) of proposals (B, P, 4) (x, y, w, h) in the IoU features (B, ...) modulated per sample.

        Differentiable in the proposals (box refinement) as well as in the features and modulation.
        """
        mod3, mod4 = modulation
        c3_t, c4_t = feat
        batch_size = c3_t.shape[0]
        c3_t_att = c3_t * mod3.reshape(batch_size, -1, 1, 1)
        c4_t_att = c4_t * mod4.reshape(batch_size, -1, 1, 1)
        num_proposals = proposals.shape[1]
        rois = _xywh_rois(proposals)
        roi3t = self.prroi_pool3t(c3_t_att, rois)
        roi4t = self.prroi_pool4t(c4_t_att, rois)
        fc34_rt = torch.cat((self.fc3_rt(roi3t), self.fc4_rt(roi4t)), dim=1)
        return self.iou_predictor(fc34_rt).reshape(batch_size, num_proposals)
