"""The ToMP network (Mayer et al., "Transforming Model Prediction for Tracking", CVPR 2022).

Module and parameter names follow pytracking's ``ToMPnet`` so that its ``.pth.tar`` checkpoints load
with ``strict=True``::

    feature_extractor            ResNet (torchvision keys), forward(images, layers) -> {"layer3": ...}
    head.feature_extractor       Sequential(Conv2d(C_backbone -> d, 3x3, no bias), InstanceL2Norm)
    head.filter_predictor        transformer (encoder + decoder), box_encoding, query_embed_fg(_decoder)
    head.classifier              LinearFilterClassifier (linear projection of the predicted filter)
    head.bb_regressor            DenseBoxRegressor (linear, 4 x [conv3x3 + GroupNorm(1) + ReLU], conv -> 4, exp)

Shapes: backbone features (N, C, H, W) with N = frames * sequences (frame-major); labels
(frames, sequences, H, W); ltrb targets (frames, sequences, 4, H, W) normalised by the crop size.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ...errors import FusionAdapterError
from ...nn.layout import flatten_frames
from ...nn.linear import linear
from ...nn.normalization import InstanceL2Norm
from ...nn.position_encoding import LinearSinePositionEncoding
from ...nn.resnet import ResNet, resnet18, resnet50, resnet101


class TransformerEncoderLayer(nn.Module):
    """Post-norm self-attention + feed-forward layer with the position added to queries and keys."""

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout = dropout

    def forward(self, src: torch.Tensor, pos: torch.Tensor, key_padding_mask: torch.Tensor | None) -> torch.Tensor:
        qk = src + pos
        attended = self.self_attn(qk, qk, src, key_padding_mask=key_padding_mask, need_weights=False)[0]
        src = self.norm1(src + F.dropout(attended, self.dropout, self.training))
        hidden = F.dropout(linear(src, self.linear1.weight, self.linear1.bias, relu=True), self.dropout, self.training)
        return self.norm2(src + F.dropout(self.linear2(hidden), self.dropout, self.training))


class TransformerDecoderLayer(nn.Module):
    """Post-norm decoder layer: query self-attention, cross-attention to the encoder memory, feed-forward."""

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout)
        self.multihead_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout = dropout

    def forward(
        self,
        tgt: torch.Tensor,
        memory: torch.Tensor,
        pos: torch.Tensor,
        query_pos: torch.Tensor,
        key_padding_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        q = tgt + query_pos
        attended = self.self_attn(q, q, tgt, need_weights=False)[0]
        tgt = self.norm1(tgt + F.dropout(attended, self.dropout, self.training))
        attended = self.multihead_attn(
            tgt + query_pos, memory + pos, memory, key_padding_mask=key_padding_mask, need_weights=False
        )[0]
        tgt = self.norm2(tgt + F.dropout(attended, self.dropout, self.training))
        hidden = F.dropout(linear(tgt, self.linear1.weight, self.linear1.bias, relu=True), self.dropout, self.training)
        return self.norm3(tgt + F.dropout(self.linear2(hidden), self.dropout, self.training))


class TransformerEncoder(nn.Module):
    """A stack of encoder layers (no final norm, as in post-norm DETR)."""

    def __init__(self, num_layers: int, d_model: int, nhead: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            TransformerEncoderLayer(d_model, nhead, dim_feedforward, dropout) for _ in range(num_layers)
        )

    def forward(self, src: torch.Tensor, pos: torch.Tensor, key_padding_mask: torch.Tensor | None) -> torch.Tensor:
        for layer in self.layers:
            src = layer(src, pos, key_padding_mask)
        return src


class TransformerDecoder(nn.Module):
    """A stack of decoder layers followed by a LayerNorm."""

    def __init__(self, num_layers: int, d_model: int, nhead: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            TransformerDecoderLayer(d_model, nhead, dim_feedforward, dropout) for _ in range(num_layers)
        )
        self.norm = nn.LayerNorm(d_model)

    def forward(
        self,
        tgt: torch.Tensor,
        memory: torch.Tensor,
        pos: torch.Tensor,
        query_pos: torch.Tensor,
        key_padding_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        for layer in self.layers:
            tgt = layer(tgt, memory, pos, query_pos, key_padding_mask)
        return self.norm(tgt)


class Transformer(nn.Module):
    """Encoder over all train + test tokens; a decoder turns the foreground query into the filter."""

    def __init__(
        self,
        d_model: int = 256,
        nhead: int = 8,
        num_encoder_layers: int = 6,
        num_decoder_layers: int = 6,
        dim_feedforward: int = 2048,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        if d_model % nhead:
            raise FusionAdapterError(f"d_model ({d_model}) must be divisible by nhead ({nhead})")
        self.encoder = TransformerEncoder(num_encoder_layers, d_model, nhead, dim_feedforward, dropout)
        self.decoder = TransformerDecoder(num_decoder_layers, d_model, nhead, dim_feedforward, dropout)
        self.d_model = d_model
        self.nhead = nhead
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(
        self, src: torch.Tensor, pos: torch.Tensor, query: torch.Tensor, key_padding_mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """src, pos: (L, B, d); query: (Q, d). Returns (decoder output (Q, B, d), encoder memory (L, B, d))."""
        query_pos = query.unsqueeze(1).expand(-1, src.shape[1], -1)
        memory = self.encoder(src, pos, key_padding_mask)
        out = self.decoder(torch.zeros_like(query_pos), memory, pos, query_pos, key_padding_mask)
        return out, memory


def _box_encoding(d_model: int) -> nn.Sequential:
    """The ltrb encoder: Conv1d 4 -> d/4 -> d -> d (kernel 1) with BatchNorm + ReLU between."""
    hidden = d_model // 4
    return nn.Sequential(
        nn.Conv1d(4, hidden, 1),
        nn.BatchNorm1d(hidden),
        nn.ReLU(),
        nn.Conv1d(hidden, d_model, 1),
        nn.BatchNorm1d(d_model),
        nn.ReLU(),
        nn.Conv1d(d_model, d_model, 1),
    )


def _frames_to_tokens(x: torch.Tensor) -> torch.Tensor:
    """(frames, seqs, C, H, W) -> (frames*H*W, seqs, C), frame-major then row-major."""
    return x.permute(0, 3, 4, 1, 2).reshape(-1, x.shape[1], x.shape[2])


class FilterPredictor(nn.Module):
    """Predicts the target model (a 1x1 filter) and the encoded test features with a transformer.

    Train tokens carry the foreground embedding weighted by the Gaussian label and the encoded ltrb
    box targets; test tokens carry the features alone (no test-frame encoding, as in the released
    ToMP-50/101). The decoder's single query is the foreground embedding itself.
    """

    def __init__(self, transformer: Transformer, feature_sz: int) -> None:
        super().__init__()
        d_model = transformer.d_model
        if d_model % 4:
            raise FusionAdapterError(f"d_model must be divisible by 4 for the position encoding, got {d_model}")
        self.transformer = transformer
        self.feature_sz = feature_sz
        self.box_encoding = _box_encoding(d_model)
        self.query_embed_fg = nn.Embedding(1, d_model)
        self.query_embed_fg_decoder = self.query_embed_fg  # shared tensor; pytracking saves both keys
        self.pos_encoding = LinearSinePositionEncoding(d_model // 2, max_spatial_resolution=feature_sz)

    def forward(
        self,
        train_feat: torch.Tensor,
        test_feat: torch.Tensor,
        train_label: torch.Tensor,
        train_ltrb_target: torch.Tensor,
        key_padding_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Features (frames, seqs, C, H, W) -> (filter (seqs, C, 1, 1), encoded test features like test_feat)."""
        if train_feat.dim() == 4:
            train_feat = train_feat.unsqueeze(1)
        if test_feat.dim() == 4:
            test_feat = test_feat.unsqueeze(1)
        if train_ltrb_target.dim() == 4:
            train_ltrb_target = train_ltrb_target.unsqueeze(1)
        if train_label.dim() == 3:
            train_label = train_label.unsqueeze(1)
        n_test, n_seq, channels, h, w = test_feat.shape
        n_train = train_feat.shape[0]

        train_tokens = _frames_to_tokens(train_feat)
        test_tokens = _frames_to_tokens(test_feat)
        label_tokens = train_label.permute(0, 2, 3, 1).reshape(-1, n_seq, 1)
        ltrb = train_ltrb_target.permute(1, 2, 0, 3, 4).reshape(n_seq, 4, -1)  # (seqs, 4, frames*H*W)
        ltrb_tokens = self.box_encoding(ltrb).permute(2, 0, 1)
        fg = self.query_embed_fg.weight.view(1, 1, -1)
        src = torch.cat([train_tokens + fg * label_tokens + ltrb_tokens, test_tokens], dim=0)

        pos_train = self.pos_encoding(*train_feat.shape[-2:], device=src.device)
        pos_test = self.pos_encoding(h, w, device=src.device)
        pos = torch.cat(
            [pos_train.flatten(1).t().repeat(n_train, 1), pos_test.flatten(1).t().repeat(n_test, 1)], dim=0
        ).unsqueeze(1).expand(-1, n_seq, -1)

        out, memory = self.transformer(src, pos, self.query_embed_fg_decoder.weight, key_padding_mask)
        weights = out[0].reshape(n_seq, channels, 1, 1)
        test_enc = memory[-n_test * h * w:].reshape(n_test, h, w, n_seq, channels).permute(0, 3, 4, 1, 2)
        return weights, test_enc

    def predict_cls_bbreg_filters_parallel(
        self,
        train_feat: torch.Tensor,
        test_feat: torch.Tensor,
        train_label: torch.Tensor,
        num_gth_frames: int,
        train_ltrb_target: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One sequence, two filters in one batch: classification from every memory frame, box
        regression from the first ``num_gth_frames`` (ground-truth) frames only (the others masked)."""
        if train_feat.dim() == 4:
            train_feat = train_feat.unsqueeze(1)
        if test_feat.dim() == 4:
            test_feat = test_feat.unsqueeze(1)
        if train_ltrb_target.dim() == 4:
            train_ltrb_target = train_ltrb_target.unsqueeze(1)
        if train_label.dim() == 3:
            train_label = train_label.unsqueeze(1)
        if train_feat.shape[1] != 1:
            raise FusionAdapterError("parallel filter prediction expects a single sequence")
        h, w = test_feat.shape[-2:]
        n_train_tokens = train_feat.shape[0] * train_feat.shape[-2] * train_feat.shape[-1]
        n_tokens = n_train_tokens + test_feat.shape[0] * h * w
        mask = torch.zeros(2, n_tokens, dtype=torch.bool, device=train_feat.device)
        mask[1, num_gth_frames * train_feat.shape[-2] * train_feat.shape[-1]:n_train_tokens] = True
        weights, test_enc = self.forward(
            train_feat.expand(-1, 2, -1, -1, -1),
            test_feat.expand(-1, 2, -1, -1, -1),
            train_label.expand(-1, 2, -1, -1),
            train_ltrb_target.expand(-1, 2, -1, -1, -1),
            key_padding_mask=mask,
        )
        return weights[:1], weights[1:], test_enc[:, :1], test_enc[:, 1:]


def apply_filter(feat: torch.Tensor, filter: torch.Tensor) -> torch.Tensor:
    """Correlate (frames, seqs, C, H, W) features with one 1x1 filter per sequence -> (frames, seqs, H, W)."""
    return torch.einsum("fschw,sc->fshw", feat, filter.reshape(filter.shape[0], -1))


class LinearFilterClassifier(nn.Module):
    """Target scores: the predicted filter, linearly projected, applied to the encoded test features."""

    def __init__(self, num_channels: int) -> None:
        super().__init__()
        self.num_channels = num_channels
        self.linear = nn.Linear(num_channels, num_channels)

    def forward(self, feat: torch.Tensor, filter: torch.Tensor) -> torch.Tensor:
        projected = self.linear(filter.reshape(-1, self.num_channels)).reshape(filter.shape)
        return apply_filter(feat, projected)


class DenseBoxRegressor(nn.Module):
    """Dense ltrb boxes: features weighted by the filter's response, a conv tower, exp of a 4-channel conv."""

    def __init__(self, num_channels: int) -> None:
        super().__init__()
        self.num_channels = num_channels
        self.linear = nn.Linear(num_channels, num_channels)
        tower: list[nn.Module] = []
        for _ in range(4):
            tower += [nn.Conv2d(num_channels, num_channels, 3, padding=1), nn.GroupNorm(1, num_channels), nn.ReLU(inplace=True)]
        self.tower = nn.Sequential(*tower)
        self.bbreg_layer = nn.Conv2d(num_channels, 4, kernel_size=3, padding=1)

    def forward(self, feat: torch.Tensor, filter: torch.Tensor) -> torch.Tensor:
        """(frames, seqs, C, H, W) -> ltrb (1, frames*seqs, 4, H, W), in units of the crop size."""
        projected = self.linear(filter.reshape(-1, self.num_channels)).reshape(filter.shape)
        attention = apply_filter(feat, projected).unsqueeze(2)
        weighted = (attention * feat).reshape(-1, self.num_channels, *feat.shape[-2:])
        return torch.exp(self.bbreg_layer(self.tower(weighted))).unsqueeze(0)


class Head(nn.Module):
    """ToMP's head: head feature extractor, filter predictor, classifier and box regressor."""

    def __init__(
        self,
        filter_predictor: FilterPredictor,
        feature_extractor: nn.Module,
        classifier: LinearFilterClassifier,
        bb_regressor: DenseBoxRegressor,
    ) -> None:
        super().__init__()
        self.filter_predictor = filter_predictor
        self.feature_extractor = feature_extractor
        self.classifier = classifier
        self.bb_regressor = bb_regressor

    def forward(
        self,
        train_feat: torch.Tensor,
        test_feat: torch.Tensor,
        train_bb: torch.Tensor,
        train_label: torch.Tensor,
        train_ltrb_target: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Backbone features (frames*seqs or frames x seqs, C, H, W) -> (scores (F_te, S, H, W), ltrb (1, F_te*S, 4, H, W))."""
        if train_bb.dim() != 3:
            raise FusionAdapterError(f"train_bb must be (frames, sequences, 4), got {tuple(train_bb.shape)}")
        num_sequences = train_bb.shape[1]
        train_feat, test_feat = flatten_frames(train_feat), flatten_frames(test_feat)
        train_feat = self.extract_head_feat(train_feat, num_sequences)
        test_feat = self.extract_head_feat(test_feat, num_sequences)
        weights, test_enc = self.filter_predictor(train_feat, test_feat, train_label, train_ltrb_target)
        return self.classifier(test_enc, weights), self.bb_regressor(test_enc, weights)

    def extract_head_feat(self, feat: torch.Tensor, num_sequences: int | None = None) -> torch.Tensor:
        """Backbone features (N, C, H, W) -> head features; reshaped to (N/S, S, d, H, W) given S sequences."""
        out = self.feature_extractor(feat)
        if num_sequences is None:
            return out
        return out.reshape(-1, num_sequences, *out.shape[-3:])

    def get_filter_and_features_in_parallel(
        self,
        train_feat: torch.Tensor,
        test_feat: torch.Tensor,
        train_label: torch.Tensor,
        num_gth_frames: int,
        train_ltrb_target: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(cls filter, bbreg filter, cls test encoding, bbreg test encoding) for online tracking."""
        return self.filter_predictor.predict_cls_bbreg_filters_parallel(
            train_feat, test_feat, train_label, num_gth_frames, train_ltrb_target
        )


@dataclass(frozen=True)
class ToMPConfig:
    """Architecture of a ToMP network; ``backbone`` is 'resnet50', 'resnet101' or 'resnet18'."""

    backbone: str = "resnet50"
    backbone_base_width: int = 64
    backbone_layers: tuple[int, ...] | None = None
    d_model: int = 256
    nhead: int = 8
    num_encoder_layers: int = 6
    num_decoder_layers: int = 6
    dim_feedforward: int = 2048
    dropout: float = 0.1
    feature_sz: int = 18
    stride: int = 16
    head_layer: str = "layer3"
    backbone_num_classes: int | None = 1000

    @property
    def crop_size(self) -> int:
        return self.feature_sz * self.stride

    def to_dict(self) -> dict:
        return asdict(self)


_BACKBONES = {"resnet18": resnet18, "resnet50": resnet50, "resnet101": resnet101}


class ToMPnet(nn.Module):
    """Backbone + ToMP head; ``forward`` is the training pass (train and test frames of several sequences)."""

    def __init__(self, feature_extractor: ResNet, head: Head, head_layer: str = "layer3", config: ToMPConfig | None = None) -> None:
        super().__init__()
        self.feature_extractor = feature_extractor
        self.head = head
        self.head_layer = [head_layer]
        self.output_layers = [head_layer]
        self.config = config

    def forward(
        self,
        train_imgs: torch.Tensor,
        test_imgs: torch.Tensor,
        train_bb: torch.Tensor,
        train_label: torch.Tensor,
        train_ltrb_target: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised crops (frames, seqs, 3, H, W) -> (target scores, dense ltrb predictions) of the test frames."""
        if train_imgs.dim() != 5 or test_imgs.dim() != 5:
            raise FusionAdapterError("ToMPnet.forward expects 5-D images (frames, sequences, 3, H, W)")
        train_feat = self.extract_backbone_features(train_imgs.reshape(-1, *train_imgs.shape[-3:]))
        test_feat = self.extract_backbone_features(test_imgs.reshape(-1, *test_imgs.shape[-3:]))
        return self.head(
            self.get_backbone_head_feat(train_feat),
            self.get_backbone_head_feat(test_feat),
            train_bb,
            train_label,
            train_ltrb_target,
        )

    def extract_backbone_features(self, im: torch.Tensor, layers: list[str] | None = None) -> OrderedDict[str, torch.Tensor]:
        """Run the backbone on normalised images (N, 3, H, W)."""
        return self.feature_extractor(im, self.output_layers if layers is None else layers)

    def get_backbone_head_feat(self, backbone_feat: dict[str, torch.Tensor]) -> torch.Tensor:
        """The backbone map the head reads (layer3)."""
        return backbone_feat[self.head_layer[0]]


def build_tomp(config: ToMPConfig) -> ToMPnet:
    """A ToMP network of the given architecture, in eval mode, with random (initialised) weights."""
    if config.backbone not in _BACKBONES:
        raise FusionAdapterError(f"unknown ToMP backbone {config.backbone!r}; choose from {sorted(_BACKBONES)}")
    backbone = _BACKBONES[config.backbone](
        layers=config.backbone_layers,
        base_width=config.backbone_base_width,
        output_layers=(config.head_layer,),
        num_classes=config.backbone_num_classes,
    )
    if backbone.out_stride(config.head_layer) != config.stride:
        raise FusionAdapterError(
            f"backbone {config.head_layer} has stride {backbone.out_stride(config.head_layer)}, config says {config.stride}"
        )
    d = config.d_model
    head_features = nn.Sequential(
        nn.Conv2d(backbone.out_channels(config.head_layer), d, kernel_size=3, padding=1, bias=False),
        InstanceL2Norm(scale=math.sqrt(1.0 / d)),
    )
    for m in head_features.modules():
        if isinstance(m, nn.Conv2d):
            n = m.kernel_size[0] * m.kernel_size[1] * m.out_channels
            nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / n))
    transformer = Transformer(
        d, config.nhead, config.num_encoder_layers, config.num_decoder_layers, config.dim_feedforward, config.dropout
    )
    head = Head(
        FilterPredictor(transformer, config.feature_sz),
        head_features,
        LinearFilterClassifier(d),
        DenseBoxRegressor(d),
    )
    return ToMPnet(backbone, head, config.head_layer, config).eval()
