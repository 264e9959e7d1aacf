"""Trans2Seg's backbone and transformer encoder as a side branch (transparency features).

Trans2Seg (Xie et al., 2021) segments transparent objects with a ResNet-50c backbone (deep stem,
output stride 16) whose last feature map is embedded (a linear layer to the embedding width) and run
through a ViT-style transformer encoder (pre-norm blocks, learned positional embedding with a class
token, final LayerNorm). The tracker uses backbone + encoder; the segmentation decoder is not needed.
Module and parameter names follow segmentron's, so a user's Trans2Seg state dict maps onto this one:
``encoder.*`` is the ResNet (torchvision layout, deep stem ``conv1.0/.1/.3/.4/.6``) and
``transformer_head.transformer.vit.*`` holds ``hybrid_embed.proj``, ``cls_token``, ``pos_embed``,
``blocks_encoder.<i>.{norm1, attn.qkv, attn.proj, norm2, mlp.fc1, mlp.fc2}`` and ``norm``.
No official checkpoint was published; load the user's (:func:`load_trans2seg_weights`) or train one
(``fusion-adapter train-side``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import kornia
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import FusionAdapterError
from ..nn.resnet import Bottleneck, ResNet
from ..registry import register_side_branch
from ..weights import bundled_weights
from .base import IMAGENET_MEAN, IMAGENET_STD, FeatureInfo, SideBranch
from .weights import (
    BranchLoadReport,
    ConfigRecord,
    install_weights,
    library_metadata,
    map_checkpoint,
    read_state_dict,
    save_branch_weights,
)

WEIGHTS_FORMAT = "fusion_adapter.trans2seg"
_CHECKPOINT_VIT_PREFIX = "transformer_head.transformer.vit."
# Decoder parts inside the ViT (checked before the encoder's prefix) and the rest of the segmentation head.
_VIT_DECODER_PREFIXES = (_CHECKPOINT_VIT_PREFIX + "blocks_decoder.", _CHECKPOINT_VIT_PREFIX + "cls_embed")
_HEAD_PREFIXES = ("transformer_head.", "auxlayer.", "seg_head.")
_CLASSIFIER_PREFIX = "encoder.fc."
# A backbone-only checkpoint (an ImageNet ResNet-50c) has the ResNet's keys without the 'encoder.' prefix.
_BACKBONE_ONLY_PREFIXES = ("conv1.", "bn1.", "layer1.", "layer2.", "layer3.", "layer4.")


@dataclass(frozen=True)
class Trans2SegConfig(ConfigRecord):
    """Sizes of the backbone (ResNet with deep stem, output stride 16) and the transformer encoder."""

    layers: tuple[int, int, int, int] = (3, 4, 6, 3)
    base_width: int = 64
    stem_width: int = 64
    embed_dim: int = 256
    depth: int = 4
    num_heads: int = 8
    mlp_ratio: float = 3.0
    pos_grid: int = 32

    def __post_init__(self) -> None:
        if self.embed_dim % self.num_heads:
            raise FusionAdapterError(f"embed_dim {self.embed_dim} must be divisible by num_heads {self.num_heads}")
        if self.depth < 1 or self.pos_grid < 1:
            raise FusionAdapterError("depth and pos_grid must be positive")


MEDIUM = Trans2SegConfig()
TINY = Trans2SegConfig(
    layers=(1, 1, 1, 1), base_width=16, stem_width=16, embed_dim=128, depth=2, num_heads=4, mlp_ratio=3.0, pos_grid=16
)


class _Attention(nn.Module):
    """Multi-head self-attention with one fused qkv projection (no bias), laid out [q | k | v]."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, length, dim = x.shape
        qkv = self.qkv(x).reshape(batch, length, 3, self.num_heads, dim // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(out.transpose(1, 2).reshape(batch, length, dim))


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class _EncoderBlock(nn.Module):
    """Pre-norm transformer block: x + attn(norm1(x)), then x + mlp(norm2(x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = _Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class _HybridEmbed(nn.Module):
    """Per-pixel linear embedding of the CNN feature map (B,C,h,w) -> tokens (B,h*w,D)."""

    def __init__(self, input_dim: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Linear(input_dim, embed_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x.flatten(2).transpose(1, 2))


class Trans2SegEncoder(nn.Module):
    """The transformer encoder of Trans2Seg over a CNN feature map; returns (B, embed_dim, h, w)."""

    def __init__(self, input_dim: int, config: Trans2SegConfig) -> None:
        super().__init__()
        dim = config.embed_dim
        self.hybrid_embed = _HybridEmbed(input_dim, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, config.pos_grid**2 + 1, dim))
        self.blocks_encoder = nn.ModuleList(
            _EncoderBlock(dim, config.num_heads, config.mlp_ratio) for _ in range(config.depth)
        )
        self.norm = nn.LayerNorm(dim)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    @property
    def pos_grid(self) -> int:
        """Side of the square grid the positional embedding was learned on."""
        return math.isqrt(self.pos_embed.shape[1] - 1)

    def position_embedding(self, height: int, width: int) -> torch.Tensor:
        """The class-token and grid embeddings, the grid resampled to (height, width) like Trans2Seg."""
        grid = self.pos_grid
        cls_pos, grid_pos = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        if (height, width) != (grid, grid):
            grid_pos = grid_pos.reshape(1, grid, grid, -1).permute(0, 3, 1, 2)
            grid_pos = kornia.geometry.transform.resize(grid_pos, (height, width), align_corners=True)
            grid_pos = grid_pos.flatten(2).transpose(1, 2)
        return torch.cat([cls_pos, grid_pos], dim=1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """CNN features (B, C, h, w) -> encoder features (B, embed_dim, h, w), class token dropped."""
        batch, _, height, width = features.shape
        tokens = self.hybrid_embed(features)
        tokens = torch.cat([self.cls_token.expand(batch, -1, -1), tokens], dim=1)
        tokens = tokens + self.position_embedding(height, width)
        for block in self.blocks_encoder:
            tokens = block(tokens)
        tokens = self.norm(tokens)[:, 1:]
        return tokens.reshape(batch, height, width, -1).permute(0, 3, 1, 2)


class Trans2SegBranch(SideBranch):
    """Trans2Seg backbone (ResNet-c, output stride 16) + transformer encoder: one map at stride 16.

    ``config`` sets the sizes (:data:`MEDIUM` is the paper's Trans2Seg-medium); the other keywords are
    :class:`SideBranch` preprocessing (Trans2Seg itself was trained on ImageNet-normalised images).
    """

    def __init__(
        self,
        config: Trans2SegConfig = MEDIUM,
        *,
        frozen: bool = True,
        tracker_mean: Sequence[float] = IMAGENET_MEAN,
        tracker_std: Sequence[float] = IMAGENET_STD,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        input_size: tuple[int, int] | None = None,
    ) -> None:
        super().__init__(
            [FeatureInfo(config.embed_dim, 16, "encoder")],
            tracker_mean=tracker_mean,
            tracker_std=tracker_std,
            mean=mean,
            std=std,
            input_size=input_size,
        )
        self.config = config
        self.encoder = ResNet(
            Bottleneck,
            config.layers,
            output_layers=("layer4",),
            base_width=config.base_width,
            deep_stem=True,
            stem_width=config.stem_width,
            output_stride=16,
            num_classes=None,
        )
        self.vit = Trans2SegEncoder(self.encoder.out_channels("layer4"), config)
        self.load_report: Trans2SegLoadReport | None = None
        if frozen:
            self.freeze()

    def backbone_features(self, x: torch.Tensor) -> torch.Tensor:
        """The ResNet's stride-16 output (B, 4*8*base_width, H/16, W/16) on preprocessed images."""
        return self.encoder(x)["layer4"]

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        return self.vit(self.backbone_features(x))

    def save(self, path: str | Path, extra: Mapping[str, torch.Tensor] | None = None, **metadata: Any) -> Path:
        """Write the weights (plus ``extra`` tensors, e.g. a ``seg_head.*`` head) and config as safetensors."""
        meta = {"format": WEIGHTS_FORMAT, "config": json.dumps(self.config.to_dict()), **metadata}
        return save_branch_weights(self, path, meta, extra)


class Trans2SegLoadReport(BranchLoadReport):
    """What a Trans2Seg checkpoint load did (see :class:`~.weights.BranchLoadReport`)."""

    REASONS = {
        "decoder": "decoder/segmentation-head keys on purpose (the side branch is backbone + encoder only)",
        "classifier": "ImageNet classifier keys (encoder.fc)",
    }


def _is_square_grid_embedding(tensor: torch.Tensor, dim: int) -> bool:
    """(1, 1 + g*g, dim): a class-token plus square-grid positional embedding of width ``dim``."""
    if tensor.dim() != 3 or tensor.shape[0] != 1 or tensor.shape[2] != dim or tensor.shape[1] < 2:
        return False
    grid = math.isqrt(tensor.shape[1] - 1)
    return grid * grid == tensor.shape[1] - 1


def _map_key(key: str) -> tuple[str | None, str | None]:
    """A checkpoint key -> (our key, None), or (None, why it is ignored: 'decoder' or 'classifier')."""
    if key.startswith("module."):
        key = key[len("module.") :]
    if key.startswith(_VIT_DECODER_PREFIXES):
        return None, "decoder"
    if key.startswith(_CHECKPOINT_VIT_PREFIX):
        return "vit." + key[len(_CHECKPOINT_VIT_PREFIX) :], None
    if key.startswith(_HEAD_PREFIXES):
        return None, "decoder"
    if key.startswith(_CLASSIFIER_PREFIX) or key.startswith("fc."):
        return None, "classifier"
    if key.startswith(_BACKBONE_ONLY_PREFIXES):
        return "encoder." + key, None
    return key, None


def load_trans2seg_weights(
    branch: Trans2SegBranch, source: str | Path | Mapping[str, torch.Tensor], *, strict: bool = True
) -> Trans2SegLoadReport:
    """Load a Trans2Seg state dict (segmentron names, or this library's) into ``branch``.

    Decoder and segmentation-head keys are ignored on purpose; a positional embedding trained at
    another resolution is adopted as is (it is resampled to each input at run time, as Trans2Seg does).
    A backbone-only ResNet checkpoint (keys ``conv1.*``, ``layer1.*``, ...) fills the backbone. With
    ``strict`` a missing, unexpected or mis-shaped key raises ``ValueError`` naming them. The report is
    returned and kept as ``branch.load_report``.
    """
    state, _ = read_state_dict(source)
    report = Trans2SegLoadReport()
    own = branch.state_dict()
    mapped = map_checkpoint(state, own, _map_key, report)
    pos_key = "vit.pos_embed"
    adopt_pos = pos_key in mapped and _is_square_grid_embedding(mapped[pos_key], own[pos_key].shape[-1])
    for key, tensor in mapped.items():
        if tuple(tensor.shape) != tuple(own[key].shape) and not (key == pos_key and adopt_pos):
            report.mismatched[key] = (tuple(tensor.shape), tuple(own[key].shape))
    report.missing = [k for k in own if k not in mapped]
    report.loaded = [k for k in mapped if k not in report.mismatched]
    if strict and not report.ok:
        hint = (
            " The checkpoint is probably a different Trans2Seg size: use 'trans2seg' for medium, or pass the "
            "matching config." if report.mismatched else ""
        )
        raise FusionAdapterError(
            f"cannot load the Trans2Seg checkpoint: {report}.{hint} Pass strict=False to load the rest."
        )
    if adopt_pos and mapped[pos_key].shape != own[pos_key].shape:
        branch.vit.pos_embed = nn.Parameter(mapped[pos_key].clone(), requires_grad=branch.vit.pos_embed.requires_grad)
    install_weights(branch, mapped, report, "Trans2Seg")
    return report


def _build(
    default: Trans2SegConfig, checkpoint: str | Path | None, strict: bool, overrides: Mapping[str, Any] | None, **kwargs: Any
) -> Trans2SegBranch:
    config = Trans2SegConfig.from_dict({**default.to_dict(), **overrides}) if overrides else default
    branch = Trans2SegBranch(config, **kwargs)
    if checkpoint is not None:
        load_trans2seg_weights(branch, checkpoint, strict=strict)
    return branch


def load_trans2seg(path: str | Path, **kwargs: Any) -> Trans2SegBranch:
    """A branch rebuilt from a safetensors file this library wrote (its metadata holds the config)."""
    metadata = library_metadata(
        path, WEIGHTS_FORMAT,
        "create the branch with fa.side_branches.create('trans2seg', checkpoint=path) and the matching config instead",
    )
    branch = Trans2SegBranch(Trans2SegConfig.from_dict(json.loads(metadata["config"])), **kwargs)
    load_trans2seg_weights(branch, path)
    return branch


@register_side_branch("trans2seg")
def trans2seg(
    checkpoint: str | Path | None = None, *, strict: bool = True, config: Mapping[str, Any] | None = None, **kwargs: Any
) -> Trans2SegBranch:
    """Trans2Seg-medium (ResNet-50c OS16, 4 layers, 256-d, 8 heads, MLP ratio 3); optional checkpoint."""
    return _build(MEDIUM, checkpoint, strict, config, **kwargs)


@register_side_branch("trans2seg_tiny")
def trans2seg_tiny(
    checkpoint: str | Path | None = None,
    *,
    pretrained: bool = False,
    strict: bool = True,
    config: Mapping[str, Any] | None = None,
    **kwargs: Any,
) -> Trans2SegBranch:
    """A small Trans2Seg of the same structure (fast on CPU); ``pretrained=True`` loads the bundled weights,
    trained on the synthetic benchmark's transparency masks (see docs/results.md)."""
    if pretrained:
        if checkpoint is not None:
            raise FusionAdapterError("pass either pretrained=True or checkpoint=..., not both")
        checkpoint = bundled_weights("trans2seg_tiny")
    return _build(TINY, checkpoint, strict, config, **kwargs)
