"""The DiMP network (Bhat et al., "Learning Discriminative Model Prediction for Tracking", ICCV 2019).

Module and parameter names follow pytracking's ``DiMPnet`` so that its ``.pth.tar`` checkpoints load with
``strict=True``::

    feature_extractor                 ResNet-18/50 (torchvision keys), forward(images, layers) -> {"layer2", "layer3"}
    classifier.feature_extractor      classification features: residual_basic_block (DiMP-18) / residual_bottleneck
                                      (DiMP-50) on layer3, ending in InstanceL2Norm (stride 16)
    classifier.filter_initializer     FilterInitializerLinear (filter_conv)
    classifier.filter_optimizer       DiMPSteepestDescentGN (log_step_length, filter_reg, label/mask/weight predictors)
    bb_regressor                      AtomIoUNet on the raw layer2 (stride 8) and layer3 (stride 16) backbone features

Every path that produces classification features calls ``classifier.feature_extractor`` as a module with a
backbone tensor as its first argument, so a forward hook there (the fusion adapter's) sees all of them.

Shapes: images (frames, sequences, 3, H, W), or flattened frame-major (frames*sequences, 3, H, W); boxes
(frames, sequences, 4) as x, y, w, h in crop pixels; proposals (test frames, sequences, P, 4); target scores
(test frames, sequences, oH, oW) with oH = feature_sz + (filter_size + 1) % 2.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import torch
from torch import nn

from ...binding import label_sigma
from ...errors import FusionAdapterError
from ...nn.iounet import AtomIoUNet
from ...nn.normalization import head_feature_scale
from ...nn.layout import frame_major_images
from ...nn.resnet import BasicBlock, ResNet, resnet18, resnet50
from .classifier import (
    DiMPSteepestDescentGN,
    FilterInitializerLinear,
    LinearFilter,
    residual_basic_block,
    residual_bottleneck,
)
from .training import OUTPUT_SIGMA_FACTOR, SEARCH_AREA_FACTOR

__all__ = ["DiMPConfig", "DiMPnet", "build_dimp"]

_BACKBONES = {"resnet18": resnet18, "resnet50": resnet50}


@dataclass(frozen=True)
class DiMPConfig:
    """Architecture of a DiMP network; the defaults are pytracking's released DiMP-50 (``dimpnet50`` as trained).

    ``backbone`` is 'resnet18' (classification features from BasicBlocks) or 'resnet50' (Bottlenecks);
    ``backbone_base_width`` / ``backbone_layers`` shrink it for tiny models. ``iou_input_dim`` / ``iou_inter_dim``
    are the IoU-Net's prediction widths (pytracking's names; the backbone channels it reads come from the backbone).
    ``init_gauss_sigma=None`` means the label sigma of the training crops: ``label_sigma(1/4, 5, feature_sz)``.
    """

    backbone: str = "resnet50"
    backbone_base_width: int = 64
    backbone_layers: tuple[int, ...] | None = None
    backbone_num_classes: int | None = 1000
    classification_layer: str = "layer3"
    bb_regressor_layer: tuple[str, str] = ("layer2", "layer3")
    clf_feat_blocks: int = 0
    clf_feat_norm: bool = True
    final_conv: bool = True
    out_feature_dim: int = 512
    filter_size: int = 4
    init_filter_norm: bool = False
    optim_iter: int = 5
    optim_init_step: float = 0.9
    optim_init_reg: float = 0.1
    init_gauss_sigma: float | None = None
    num_dist_bins: int = 100
    bin_displacement: float = 0.1
    mask_init_factor: float = 3.0
    score_act: str = "relu"
    act_param: float | None = None
    target_mask_act: str = "sigmoid"
    detach_length: float = float("inf")
    iou_input_dim: tuple[int, int] = (256, 256)
    iou_inter_dim: tuple[int, int] = (256, 256)
    feature_sz: int = 18
    stride: int = 16

    @property
    def crop_size(self) -> int:
        """Side of the square crops in pixels (feature_sz cells of ``stride`` pixels)."""
        return self.feature_sz * self.stride

    @property
    def score_sz(self) -> int:
        """Side of the target score map: an even filter adds one row and column to the feature grid."""
        return self.feature_sz + (self.filter_size + 1) % 2

    @property
    def feature_norm_scale(self) -> float:
        """InstanceL2Norm scale of the classification features, sqrt(1 / (C * k * k)): an adapter writing into
        them must end with the same (``FeatureFusionAdapter(out_norm_scale=...)``)."""
        return head_feature_scale(self.out_feature_dim, self.filter_size)

    @property
    def gauss_sigma(self) -> float:
        """The optimizer's initial label sigma in cells (``init_gauss_sigma`` or the training-label sigma)."""
        if self.init_gauss_sigma is not None:
            return float(self.init_gauss_sigma)
        return label_sigma(OUTPUT_SIGMA_FACTOR, SEARCH_AREA_FACTOR, self.feature_sz)

    def to_dict(self) -> dict:
        """The fields as a plain dict (for logs and sidecar files)."""
        return asdict(self)


class DiMPnet(nn.Module):
    """Backbone + DiMP target classifier + IoU-Net; ``forward`` is pytracking's training pass."""

    def __init__(
        self,
        feature_extractor: ResNet,
        classifier: LinearFilter,
        bb_regressor: AtomIoUNet,
        classification_layer: str | Sequence[str] = "layer3",
        bb_regressor_layer: Sequence[str] = ("layer2", "layer3"),
        config: DiMPConfig | None = None,
    ) -> None:
        super().__init__()
        layers = [classification_layer] if isinstance(classification_layer, str) else list(classification_layer)
        if len(layers) != 1:
            raise FusionAdapterError(f"DiMPnet classifies one backbone layer, got classification_layer={layers}")
        if len(bb_regressor_layer) != 2:
            raise FusionAdapterError(
                f"the IoU-Net reads two backbone layers, got bb_regressor_layer={bb_regressor_layer}"
            )
        self.feature_extractor = feature_extractor
        self.classifier = classifier
        self.bb_regressor = bb_regressor
        self.classification_layer = layers
        self.bb_regressor_layer = list(bb_regressor_layer)
        self.output_layers = sorted(set(self.classification_layer + self.bb_regressor_layer))
        self.config = config

    def forward(
        self,
        train_imgs: torch.Tensor,
        test_imgs: torch.Tensor,
        train_bb: torch.Tensor,
        test_proposals: torch.Tensor,
        *args,
        **kwargs,
    ) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Normalised crops -> (test scores of every filter iterate, initial filter first; IoUs (F_te, S, P)).

        ``train_bb`` (F_tr, S, 4) are the train frames' target boxes, ``test_proposals`` (F_te, S, P, 4) the boxes
        whose IoU with the test target is predicted (relative to train frame 0's target). Extra arguments go to the
        filter optimizer (e.g. ``num_iter=``).
        """
        if train_bb.dim() != 3:
            raise FusionAdapterError(f"train_bb must be (frames, sequences, 4), got {tuple(train_bb.shape)}")
        if test_proposals.dim() != 4:
            raise FusionAdapterError(
                f"test_proposals must be (frames, sequences, proposals, 4), got {tuple(test_proposals.shape)}"
            )
        train_imgs = frame_major_images(train_imgs, train_bb.shape[0] * train_bb.shape[1], "DiMPnet.forward train_imgs")
        test_imgs = frame_major_images(test_imgs, test_proposals.shape[0] * test_proposals.shape[1], "DiMPnet.forward test_imgs")
        train_feat = self.extract_backbone_features(train_imgs)
        test_feat = self.extract_backbone_features(test_imgs)
        target_scores = self.classifier(
            self.get_backbone_clf_feat(train_feat), self.get_backbone_clf_feat(test_feat), train_bb, *args, **kwargs
        )
        iou_pred = self.bb_regressor(
            self.get_backbone_bbreg_feat(train_feat), self.get_backbone_bbreg_feat(test_feat), train_bb, test_proposals
        )
        return target_scores, iou_pred

    def extract_backbone_features(
        self, im: torch.Tensor, layers: Sequence[str] | None = None
    ) -> OrderedDict[str, torch.Tensor]:
        """Run the backbone on normalised images (N, 3, H, W); default layers: ``output_layers``."""
        return self.feature_extractor(im, self.output_layers if layers is None else list(layers))

    def get_backbone_clf_feat(self, backbone_feat: dict[str, torch.Tensor]) -> torch.Tensor:
        """The backbone map the classifier reads (layer3)."""
        return backbone_feat[self.classification_layer[0]]

    def get_backbone_bbreg_feat(self, backbone_feat: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        """The two backbone maps the IoU-Net reads, [layer2, layer3]."""
        return [backbone_feat[layer] for layer in self.bb_regressor_layer]

    def extract_classification_feat(self, backbone_feat: dict[str, torch.Tensor]) -> torch.Tensor:
        """Classification features (N, C, H, W) of backbone features (through ``classifier.feature_extractor``)."""
        return self.classifier.extract_classification_feat(self.get_backbone_clf_feat(backbone_feat))

    def extract_features(self, im: torch.Tensor, layers: Sequence[str] | None = None) -> OrderedDict[str, torch.Tensor]:
        """Backbone layers and/or ``'classification'`` features of images, in the order asked (default: IoU-Net
        layers then classification)."""
        layers = [*self.bb_regressor_layer, "classification"] if layers is None else list(layers)
        wanted = [layer for layer in layers if layer != "classification"]
        if "classification" in layers:
            wanted += self.classification_layer
        feat = self.extract_backbone_features(im, sorted(set(wanted)))
        if "classification" in layers:
            feat["classification"] = self.extract_classification_feat(feat)
        return OrderedDict((layer, feat[layer]) for layer in layers)


def build_dimp(config: DiMPConfig) -> DiMPnet:
    """A DiMP network of the given architecture, in eval mode, with random (pytracking-style initialised) weights."""
    if config.backbone not in _BACKBONES:
        raise FusionAdapterError(f"unknown DiMP backbone {config.backbone!r}; choose from {sorted(_BACKBONES)}")
    clf_layer = config.classification_layer
    bb_layers = tuple(config.bb_regressor_layer)
    backbone = _BACKBONES[config.backbone](
        layers=config.backbone_layers,
        base_width=config.backbone_base_width,
        output_layers=tuple(sorted({clf_layer, *bb_layers})),
        num_classes=config.backbone_num_classes,
    )
    if backbone.out_stride(clf_layer) != config.stride:
        raise FusionAdapterError(
            f"backbone {clf_layer} has stride {backbone.out_stride(clf_layer)}, config says {config.stride}"
        )
    iou_strides = tuple(backbone.out_stride(layer) for layer in bb_layers)
    if iou_strides != (8, 16):
        raise FusionAdapterError(f"the IoU-Net pools strides (8, 16); backbone layers {bb_layers} have {iou_strides}")

    clf_in = backbone.out_channels(clf_layer)
    clf_dim = config.out_feature_dim
    if not config.final_conv and clf_dim != clf_in:
        raise FusionAdapterError(
            f"out_feature_dim={clf_dim} needs final_conv=True (without it the features keep {clf_in} channels)"
        )
    norm_scale = config.feature_norm_scale
    if isinstance(backbone.layer1[0], BasicBlock):  # ResNet-18/34: DiMP-18's block; Bottleneck nets: DiMP-50's
        clf_features = residual_basic_block(
            feature_dim=clf_in, num_blocks=config.clf_feat_blocks, l2norm=config.clf_feat_norm,
            final_conv=config.final_conv, norm_scale=norm_scale, out_dim=clf_dim,
        )
    else:
        clf_features = residual_bottleneck(
            feature_dim=clf_in // 4, num_blocks=config.clf_feat_blocks, l2norm=config.clf_feat_norm,
            final_conv=config.final_conv, norm_scale=norm_scale, out_dim=clf_dim, input_dim=clf_in,
        )
    initializer = FilterInitializerLinear(
        filter_size=config.filter_size, feature_dim=clf_dim, feature_stride=config.stride,
        filter_norm=config.init_filter_norm,
    )
    optimizer = DiMPSteepestDescentGN(
        num_iter=config.optim_iter,
        feat_stride=config.stride,
        init_step_length=config.optim_init_step,
        init_filter_reg=config.optim_init_reg,
        init_gauss_sigma=config.gauss_sigma,
        num_dist_bins=config.num_dist_bins,
        bin_displacement=config.bin_displacement,
        mask_init_factor=config.mask_init_factor,
        score_act=config.score_act,
        act_param=config.act_param,
        mask_act=config.target_mask_act,
        detach_length=config.detach_length,
    )
    classifier = LinearFilter(config.filter_size, initializer, optimizer, clf_features)
    bb_regressor = AtomIoUNet(
        input_dim=tuple(backbone.out_channels(layer) for layer in bb_layers),
        pred_input_dim=config.iou_input_dim,
        pred_inter_dim=config.iou_inter_dim,
    )
    return DiMPnet(backbone, classifier, bb_regressor, clf_layer, bb_layers, config).eval()
