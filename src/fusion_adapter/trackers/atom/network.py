"""The ATOM network (Danelljan et al., "ATOM: Accurate Tracking by Overlap Maximization", CVPR 2019).

What ATOM learns offline is its IoU predictor; the target classifier is trained online by the tracker. Module and
parameter names follow pytracking's ``ATOMnet`` so that its ``.pth.tar`` checkpoints load with ``strict=True``::

    feature_extractor     ResNet-18 (torchvision keys, layer4 and fc included), forward(images, layers) -> OrderedDict
    bb_regressor          AtomIoUNet on layer2 (stride 8) and layer3 (stride 16)

The online classifier reads ``layer3`` too (pytracking normalises it per sample to unit RMS first). Every path here
that produces backbone features calls ``feature_extractor`` as a module with the images as its first argument, so a
forward hook on it (the fusion adapter's, which replaces the ``layer3`` entry of the returned dict) sees them all.

Shapes: images (frames, sequences, 3, H, W), or flattened frame-major (frames*sequences, 3, H, W); boxes
(frames, sequences, 4) as x, y, w, h in crop pixels; proposals (test frames, sequences, P, 4); IoUs (test frames,
sequences, P).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import torch
from torch import nn

from ...errors import FusionAdapterError
from ...nn.iounet import AtomIoUNet
from ...nn.layout import frame_major_images
from ...nn.resnet import ResNet, resnet18, resnet50

__all__ = ["CLASSIFICATION_LAYER", "ATOMConfig", "ATOMnet", "build_atom"]

#: The backbone layer the online classifier reads and the fusion adapter replaces.
CLASSIFICATION_LAYER = "layer3"

_BACKBONES = {"resnet18": (resnet18, 1), "resnet50": (resnet50, 4)}  # builder, block expansion


@dataclass(frozen=True)
class ATOMConfig:
    """Architecture of an ATOM network; the defaults are pytracking's released ATOM (``atom_resnet18``).

    ``backbone`` is 'resnet18' (or 'resnet50', pytracking's ``atom_resnet50``); ``backbone_base_width`` /
    ``backbone_layers`` / ``backbone_num_classes`` shrink it for tiny models. ``iou_input_dim`` / ``iou_inter_dim``
    are the IoU-Net's prediction widths (pytracking's names; the backbone channels it reads, (128, 256) for
    ResNet-18, come from the backbone). ``extractor_grad=False`` freezes the backbone as pytracking does (its ATOM
    trains the IoU-Net on an ImageNet backbone); a network trained from scratch needs True.
    """

    backbone: str = "resnet18"
    backbone_base_width: int = 64
    backbone_layers: tuple[int, ...] | None = None
    backbone_num_classes: int | None = 1000
    bb_regressor_layer: tuple[str, str] = ("layer2", "layer3")
    iou_input_dim: tuple[int, int] = (256, 256)
    iou_inter_dim: tuple[int, int] = (256, 256)
    feature_sz: int = 18
    stride: int = 16
    extractor_grad: bool = False

    @property
    def crop_size(self) -> int:
        """Side of the square crops in pixels (feature_sz cells of ``stride`` pixels): 288 for ATOM."""
        return self.feature_sz * self.stride

    @property
    def feature_dim(self) -> int:
        """Channels of the fused ``layer3`` features (256 for ResNet-18, 1024 for ResNet-50)."""
        if self.backbone not in _BACKBONES:
            raise FusionAdapterError(f"unknown ATOM backbone {self.backbone!r}; choose from {sorted(_BACKBONES)}")
        return self.backbone_base_width * 4 * _BACKBONES[self.backbone][1]

    def to_dict(self) -> dict:
        """The fields as a plain dict (for logs and sidecar files)."""
        return asdict(self)


class ATOMnet(nn.Module):
    """Backbone + IoU-Net; ``forward`` is pytracking's training pass (IoUs of test-frame proposals)."""

    def __init__(
        self,
        feature_extractor: ResNet,
        bb_regressor: AtomIoUNet,
        bb_regressor_layer: Sequence[str] = ("layer2", "layer3"),
        extractor_grad: bool = False,
        config: ATOMConfig | None = None,
    ) -> None:
        super().__init__()
        if len(bb_regressor_layer) != 2:
            raise FusionAdapterError(
                f"the IoU-Net reads two backbone layers, got bb_regressor_layer={list(bb_regressor_layer)}"
            )
        self.feature_extractor = feature_extractor
        self.bb_regressor = bb_regressor
        self.bb_regressor_layer = list(bb_regressor_layer)
        self.output_layers = sorted({*self.bb_regressor_layer, CLASSIFICATION_LAYER})
        self.config = config
        if not extractor_grad:
            self.feature_extractor.requires_grad_(False)

    def forward(
        self, train_imgs: torch.Tensor, test_imgs: torch.Tensor, train_bb: torch.Tensor, test_proposals: torch.Tensor
    ) -> torch.Tensor:
        """Normalised crops -> predicted IoUs (F_te, S, P) of ``test_proposals`` (F_te, S, P, 4) with the test target,
        which train frame 0's box ``train_bb`` (F_tr, S, 4) names."""
        if train_bb.dim() != 3 or train_bb.shape[-1] != 4:
            raise FusionAdapterError(f"train_bb must be (frames, sequences, 4), got {tuple(train_bb.shape)}")
        if test_proposals.dim() != 4 or test_proposals.shape[-1] != 4:
            raise FusionAdapterError(
                f"test_proposals must be (frames, sequences, proposals, 4), got {tuple(test_proposals.shape)}"
            )
        if test_proposals.shape[1] != train_bb.shape[1]:
            raise FusionAdapterError(
                f"train_bb has {train_bb.shape[1]} sequences but test_proposals {test_proposals.shape[1]}"
            )
        train_imgs = frame_major_images(train_imgs, train_bb.shape[0] * train_bb.shape[1], "ATOMnet.forward train_imgs")
        test_imgs = frame_major_images(test_imgs, test_proposals.shape[0] * test_proposals.shape[1], "ATOMnet.forward test_imgs")
        train_feat = self.get_backbone_bbreg_feat(self.extract_backbone_features(train_imgs))
        test_feat = self.get_backbone_bbreg_feat(self.extract_backbone_features(test_imgs))
        return self.bb_regressor(train_feat, test_feat, train_bb, test_proposals)

    def extract_backbone_features(
        self, im: torch.Tensor, layers: Sequence[str] | None = None
    ) -> OrderedDict[str, torch.Tensor]:
        """Run the backbone on normalised images (N, 3, H, W); default layers: the IoU-Net's (layer2, layer3)."""
        return self.feature_extractor(im, self.bb_regressor_layer if layers is None else list(layers))

    def extract_features(self, im: torch.Tensor, layers: Sequence[str]) -> OrderedDict[str, torch.Tensor]:
        """Backbone layers of normalised images, in the order asked (what pytracking's ATOM tracker calls)."""
        return self.feature_extractor(im, list(layers))

    def get_backbone_bbreg_feat(self, backbone_feat: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        """The two backbone maps the IoU-Net reads, [layer2, layer3]."""
        missing = [layer for layer in self.bb_regressor_layer if layer not in backbone_feat]
        if missing:
            raise FusionAdapterError(
                f"the IoU-Net reads {self.bb_regressor_layer} but the backbone features lack {missing}"
            )
        return [backbone_feat[layer] for layer in self.bb_regressor_layer]


def build_atom(config: ATOMConfig) -> ATOMnet:
    """An ATOM network of the given architecture, in eval mode, with random (pytracking-style initialised) weights."""
    if config.backbone not in _BACKBONES:
        raise FusionAdapterError(f"unknown ATOM backbone {config.backbone!r}; choose from {sorted(_BACKBONES)}")
    bb_layers = tuple(config.bb_regressor_layer)
    backbone = _BACKBONES[config.backbone][0](
        layers=config.backbone_layers,
        base_width=config.backbone_base_width,
        output_layers=tuple(sorted({*bb_layers, CLASSIFICATION_LAYER})),
        num_classes=config.backbone_num_classes,
    )
    if backbone.out_stride(CLASSIFICATION_LAYER) != config.stride:
        raise FusionAdapterError(
            f"backbone {CLASSIFICATION_LAYER} has stride {backbone.out_stride(CLASSIFICATION_LAYER)}, "
            f"config says {config.stride}"
        )
    iou_strides = tuple(backbone.out_stride(layer) for layer in bb_layers)
    if iou_strides != (8, 16):
        raise FusionAdapterError(f"the IoU-Net pools strides (8, 16); backbone layers {bb_layers} have {iou_strides}")
    bb_regressor = AtomIoUNet(
        input_dim=tuple(backbone.out_channels(layer) for layer in bb_layers),
        pred_input_dim=config.iou_input_dim,
        pred_inter_dim=config.iou_inter_dim,
    )
    return ATOMnet(backbone, bb_regressor, bb_layers, config.extractor_grad, config).eval()
