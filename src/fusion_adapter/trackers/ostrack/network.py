"""The OSTrack network (Ye et al., "Joint Feature Learning and Relation Modeling for Tracking: A One-Stream
Framework", ECCV 2022): one ViT over template and search tokens together, then a centre head on the search tokens.

Module and parameter names follow botaoye/OSTrack's ``OSTrack`` (and timm's ViT inside it), so that the released
``OSTrack_ep0300.pth.tar`` checkpoints (weights under ``'net'``) load with ``strict=True``::

    backbone.patch_embed.proj       Conv2d(3 -> C, 16x16, stride 16), one for both images
    backbone.cls_token, pos_embed   the ImageNet ViT's class token and 14x14 (+1) positional embedding (unused)
    backbone.pos_embed_z / _x       the positional embedding cut to the template / search grids (bicubic)
    backbone.blocks.N               norm1, attn.qkv, attn.proj, norm2, mlp.fc1, mlp.fc2 (pre-norm ViT block)
    backbone.norm                   the final LayerNorm (eps 1e-6)
    box_head.convK_{ctr,offset,size}  CenterPredictor: 4 x (conv3x3 + BatchNorm + ReLU), then conv1x1 to 1 / 2 / 2

``OSTrack.forward(template, search, ce_template_mask=None, ce_keep_rate=None, return_last_attn=False)`` returns
OSTrack's dict: ``pred_boxes`` (B, 1, 4) cx, cy, w, h as fractions of the search crop, ``score_map``, ``size_map``,
``offset_map`` (B, 1 / 2 / 2, h, w), ``backbone_feat`` (B, L_z + L_x, C) and the backbone's ``attn`` (the last
block's attention; None without CE) and, with candidate elimination (CE), ``removed_indexes_s`` (one (B, n) tensor of
dropped search-token indexes per CE block). The backbone is called as ``backbone(z=template, x=search, ...)`` and
returns ``(tokens, aux_dict)``; its tokens are the template tokens followed by the search tokens, the ones CE dropped
back as zeros at their places (OSTrack's ``recover_tokens``), after the final norm. ``box_head.cal_bbox`` reads the
box at the arg-max of a (windowed) score map, so OSTrack's own tracker and training code run this network unchanged.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ...errors import FusionAdapterError

__all__ = [
    "Attention",
    "Block",
    "CenterPredictor",
    "OSTrack",
    "OSTrackConfig",
    "PatchEmbed",
    "VisionTransformer",
    "build_ostrack",
    "candidate_elimination",
    "ctr_point_mask",
]


@dataclass(frozen=True)
class OSTrackConfig:
    """Architecture of an OSTrack network; the defaults are ``vitb_256_mae_ce_32x4_ep300`` (ViT-B/16, CE at blocks
    3, 6 and 9 keeping 70 % of the search tokens each, 128 / 256 px template / search crops, head channels 256).

    ``ce_loc=()`` gives the network without candidate elimination (``vitb_256_mae_32x4_ep300``); ``ce_keep_ratio``
    is one ratio for every CE block or one per block. ``pos_embed_size`` is the image size the ViT's positional
    embedding was made for (224: the 14 x 14 grid of ImageNet, cut to the template and search grids).
    """

    embed_dim: int = 768
    depth: int = 12
    num_heads: int = 12
    mlp_ratio: float = 4.0
    head_channels: int = 256
    ce_loc: tuple[int, ...] = (3, 6, 9)
    ce_keep_ratio: float | tuple[float, ...] = 0.7
    template_size: int = 128
    search_size: int = 256
    patch_size: int = 16
    pos_embed_size: int = 224

    def __post_init__(self) -> None:
        ce_loc = tuple(int(i) for i in (self.ce_loc or ()))
        object.__setattr__(self, "ce_loc", ce_loc)
        if isinstance(self.ce_keep_ratio, (list, tuple)):
            object.__setattr__(self, "ce_keep_ratio", tuple(float(r) for r in self.ce_keep_ratio))
        ratios = self.keep_ratios
        if self.embed_dim % self.num_heads:
            raise FusionAdapterError(f"embed_dim ({self.embed_dim}) must be divisible by num_heads ({self.num_heads})")
        if self.head_channels % 8 or self.head_channels < 8:
            raise FusionAdapterError(f"head_channels must be a positive multiple of 8, got {self.head_channels}")
        for name in ("template_size", "search_size", "pos_embed_size"):
            if getattr(self, name) % self.patch_size or getattr(self, name) <= 0:
                raise FusionAdapterError(
                    f"{name} ({getattr(self, name)}) must be a positive multiple of patch_size ({self.patch_size})"
                )
        if len(set(ce_loc)) != len(ce_loc) or any(not 0 <= i < self.depth for i in ce_loc):
            raise FusionAdapterError(f"ce_loc must name distinct blocks 0..{self.depth - 1}, got {list(ce_loc)}")
        if len(ratios) != len(ce_loc) or any(not 0.0 < r <= 1.0 for r in ratios):
            raise FusionAdapterError(
                f"ce_keep_ratio must be one ratio in (0, 1] or one per CE block ({len(ce_loc)}), "
                f"got {self.ce_keep_ratio}"
            )

    @property
    def keep_ratios(self) -> tuple[float, ...]:
        """The keep ratio of each CE block, in the order of ``ce_loc``."""
        if isinstance(self.ce_keep_ratio, tuple):
            return self.ce_keep_ratio
        return (float(self.ce_keep_ratio),) * len(self.ce_loc)

    @property
    def stride(self) -> int:
        """Pixels per token (the patch size)."""
        return self.patch_size

    @property
    def template_feat_size(self) -> int:
        return self.template_size // self.patch_size

    @property
    def search_feat_size(self) -> int:
        """Side of the head's score map (16 for 256 px search crops)."""
        return self.search_size // self.patch_size

    @property
    def candidate_elimination(self) -> bool:
        return bool(self.ce_loc)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def ctr_point_mask(template_feat_size: int, batch: int = 1, device: torch.device | str | None = None) -> torch.Tensor:
    """OSTrack's ``CTR_POINT`` CE template mask (batch, L_z): only the centre template token, index
    ``(n - 1) // 2`` in both directions (3 of 8 for 128 px templates, 5 of 12 for 192 px)."""
    centre = (template_feat_size - 1) // 2
    mask = torch.zeros(batch, template_feat_size, template_feat_size, dtype=torch.bool, device=device)
    mask[:, centre, centre] = True
    return mask.flatten(1)


class PatchEmbed(nn.Module):
    """Images (B, 3, H, W) -> tokens (B, H/p * W/p, C) by one p x p convolution of stride p (timm's layout)."""

    def __init__(self, patch_size: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.proj(images).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Multi-head self-attention that also returns its attention weights (B, heads, N, N), which CE reads."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        batch, tokens, dim = x.shape
        qkv = self.qkv(x).reshape(batch, tokens, 3, self.num_heads, dim // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        attn = ((q @ k.transpose(-2, -1)) * self.scale).softmax(dim=-1)
        out = (attn @ v).transpose(1, 2).reshape(batch, tokens, dim)
        return self.proj(out), attn


class Mlp(nn.Module):
    """fc1 -> GELU -> fc2 (timm's names)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


def candidate_elimination(
    attn: torch.Tensor,
    tokens: torch.Tensor,
    lens_t: int,
    keep_ratio: float,
    global_index: torch.Tensor,
    template_mask: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Drop the search tokens the template attends to least; returns (tokens, kept indexes, removed indexes).

    Each search token is scored by the attention it receives from the template tokens in ``template_mask``
    ((B or 1, L_t) bool; None: all of them), averaged over those tokens and then over the heads; the
    ``ceil(keep_ratio * L_s)`` best stay, in the order of a descending sort. ``global_index`` (B, L_s) holds the
    original positions of the current search tokens. Nothing is dropped (None removed) when all would stay.
    """
    lens_s = attn.shape[-1] - lens_t
    lens_keep = math.ceil(keep_ratio * lens_s)
    if lens_keep == lens_s:
        return tokens, global_index, None
    attn_t = attn[:, :, :lens_t, lens_t:]
    if template_mask is None:
        scores = attn_t.mean(dim=2)
    else:
        weights = template_mask.to(attn_t.dtype)[:, None, :, None]
        scores = (attn_t * weights).sum(dim=2) / weights.sum(dim=2)
    order = torch.sort(scores.mean(dim=1), dim=1, descending=True).indices
    kept, dropped = order[:, :lens_keep], order[:, lens_keep:]
    search = tokens[:, lens_t:].gather(1, kept.unsqueeze(-1).expand(-1, -1, tokens.shape[-1]))
    return (
        torch.cat([tokens[:, :lens_t], search], dim=1),
        global_index.gather(1, kept),
        global_index.gather(1, dropped),
    )


class Block(nn.Module):
    """Pre-norm ViT block; with ``keep_ratio`` < 1 it drops search tokens after its attention (OSTrack's CEBlock)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, keep_ratio: float = 1.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.keep_ratio = keep_ratio

    def forward(
        self,
        x: torch.Tensor,
        lens_t: int,
        global_index: torch.Tensor,
        template_mask: torch.Tensor | None = None,
        keep_rate: float | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """-> (tokens, search-token positions, removed positions or None, attention weights)."""
        attended, attn = self.attn(self.norm1(x))
        x = x + attended
        removed = None
        if self.keep_ratio < 1 and (keep_rate is None or keep_rate < 1):
            ratio = self.keep_ratio if keep_rate is None else keep_rate
            x, global_index, removed = candidate_elimination(attn, x, lens_t, ratio, global_index, template_mask)
        return x + self.mlp(self.norm2(x)), global_index, removed, attn


def _trunc_normal(tensor: torch.Tensor, std: float = 0.02) -> None:
    nn.init.trunc_normal_(tensor, std=std, a=-2.0, b=2.0)


class VisionTransformer(nn.Module):
    """OSTrack's joint backbone: template and search patches (one patch embedding, their own positional
    embeddings) concatenated ``[z; x]`` without a class token, then the blocks (with CE where ``ce_loc`` says) and
    the final norm. ``forward(z, x, ...)`` returns ``(tokens, aux_dict)``: see the module docstring."""

    def __init__(self, config: OSTrackConfig) -> None:
        super().__init__()
        dim = config.embed_dim
        grid = config.pos_embed_size // config.patch_size
        self.embed_dim = dim
        self.patch_size = config.patch_size
        self.ce_loc = config.ce_loc
        self.patch_embed = PatchEmbed(config.patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, dim))
        self.pos_embed_z = nn.Parameter(torch.zeros(1, config.template_feat_size**2, dim))
        self.pos_embed_x = nn.Parameter(torch.zeros(1, config.search_feat_size**2, dim))
        ratios = dict(zip(config.ce_loc, config.keep_ratios))
        self.blocks = nn.Sequential(
            *(Block(dim, config.num_heads, config.mlp_ratio, ratios.get(i, 1.0)) for i in range(config.depth))
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(
        self,
        z: torch.Tensor,
        x: torch.Tensor,
        ce_template_mask: torch.Tensor | None = None,
        ce_keep_rate: float | None = None,
        return_last_attn: bool = False,
    ) -> tuple[torch.Tensor, dict[str, Any]]:
        """Template (B, 3, H_z, W_z) and search (B, 3, H_x, W_x) images -> (B, L_z + L_x, C) tokens, aux dict."""
        batch = x.shape[0]
        z = self.patch_embed(z) + self.pos_embed_z
        x = self.patch_embed(x) + self.pos_embed_x
        lens_z, lens_x = z.shape[1], x.shape[1]
        tokens = torch.cat([z, x], dim=1)
        positions = torch.arange(lens_x, device=x.device, dtype=torch.float32).expand(batch, -1)
        removed_indexes: list[torch.Tensor | None] = []
        attn = None
        for index, block in enumerate(self.blocks):
            tokens, positions, removed, attn = block(tokens, lens_z, positions, ce_template_mask, ce_keep_rate)
            if index in self.ce_loc:
                removed_indexes.append(removed)
        tokens = self.norm(tokens)
        template, search = tokens[:, :lens_z], tokens[:, lens_z:]
        if removed_indexes and removed_indexes[0] is not None:
            index = positions.long().unsqueeze(-1).expand(-1, -1, search.shape[-1])
            search = search.new_zeros(batch, lens_x, search.shape[-1]).scatter(1, index, search)
        tokens = torch.cat([template, search], dim=1)
        if not self.ce_loc:
            return tokens, {"attn": None}
        return tokens, {"attn": attn, "removed_indexes_s": removed_indexes}

    def resize_pos_embed(self, template_size: int, search_size: int) -> None:
        """Cut ``pos_embed_z`` / ``pos_embed_x`` from the ImageNet grid of ``pos_embed`` (class token dropped),
        resized bicubically to the template and search grids, as OSTrack's ``finetune_track`` does."""
        grid = int(math.isqrt(self.pos_embed.shape[1] - 1))
        patch = self.pos_embed[:, 1:].detach().transpose(1, 2).reshape(1, self.embed_dim, grid, grid)
        for name, size in (("pos_embed_z", template_size), ("pos_embed_x", search_size)):
            side = size // self.patch_size
            resized = F.interpolate(patch, size=(side, side), mode="bicubic", align_corners=False)
            getattr(self, name).data.copy_(resized.flatten(2).transpose(1, 2))


def _conv_bn_relu(in_planes: int, out_planes: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_planes, out_planes, kernel_size=3, padding=1), nn.BatchNorm2d(out_planes), nn.ReLU(inplace=True)
    )


class CenterPredictor(nn.Module):
    """OSTrack's centre head: score (1), offset (2) and size (2) maps from three conv towers over the search map."""

    def __init__(self, inplanes: int, channel: int, feat_sz: int, stride: int) -> None:
        super().__init__()
        self.feat_sz = feat_sz
        self.stride = stride
        self.img_sz = feat_sz * stride
        widths = [inplanes, channel, channel // 2, channel // 4, channel // 8]
        for branch, outputs in (("ctr", 1), ("offset", 2), ("size", 2)):
            for k in range(4):
                self.add_module(f"conv{k + 1}_{branch}", _conv_bn_relu(widths[k], widths[k + 1]))
            self.add_module(f"conv5_{branch}", nn.Conv2d(widths[4], outputs, kernel_size=1))
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def _tower(self, branch: str, x: torch.Tensor) -> torch.Tensor:
        for k in range(1, 6):
            x = getattr(self, f"conv{k}_{branch}")(x)
        return x

    def get_score_map(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(score map, size map) sigmoid-clamped to [1e-4, 1 - 1e-4], and the raw offset map."""
        score = self._tower("ctr", x).sigmoid().clamp(min=1e-4, max=1 - 1e-4)
        size = self._tower("size", x).sigmoid().clamp(min=1e-4, max=1 - 1e-4)
        return score, size, self._tower("offset", x)

    def forward(
        self, x: torch.Tensor, gt_score_map: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Search map (B, C, h, w) -> (score map, box (B, 4), size map, offset map); the box is read at the peak of
        the score map (of ``gt_score_map`` (B, h, w) when given)."""
        score, size, offset = self.get_score_map(x)
        peak_map = score if gt_score_map is None else gt_score_map.unsqueeze(1)
        return score, self.cal_bbox(peak_map, size, offset), size, offset

    def cal_bbox(
        self,
        score_map_ctr: torch.Tensor,
        size_map: torch.Tensor,
        offset_map: torch.Tensor,
        return_score: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """The box (B, 4) cx, cy, w, h in fractions of the search crop at the arg-max cell of ``score_map_ctr``:
        its cell plus the offset there, and the size there (with ``return_score`` also the peak (B, 1))."""
        max_score, idx = torch.max(score_map_ctr.flatten(1), dim=1, keepdim=True)
        idx_y = torch.div(idx, self.feat_sz, rounding_mode="floor")
        idx_x = idx % self.feat_sz
        gather = idx.unsqueeze(1).expand(idx.shape[0], 2, 1)
        size = size_map.flatten(2).gather(dim=2, index=gather)
        offset = offset_map.flatten(2).gather(dim=2, index=gather).squeeze(-1)
        bbox = torch.cat(
            [
                (idx_x.float() + offset[:, :1]) / self.feat_sz,
                (idx_y.float() + offset[:, 1:]) / self.feat_sz,
                size.squeeze(-1),
            ],
            dim=1,
        )
        return (bbox, max_score) if return_score else bbox


class OSTrack(nn.Module):
    """Backbone + centre head under OSTrack's names; ``forward`` is OSTrack's (see the module docstring)."""

    def __init__(self, backbone: VisionTransformer, box_head: CenterPredictor, config: OSTrackConfig) -> None:
        super().__init__()
        self.backbone = backbone
        self.box_head = box_head
        self.aux_loss = False
        self.head_type = "CENTER"
        self.feat_sz_s = int(box_head.feat_sz)
        self.feat_len_s = int(box_head.feat_sz**2)
        self.config = config

    def forward(
        self,
        template: torch.Tensor,
        search: torch.Tensor,
        ce_template_mask: torch.Tensor | None = None,
        ce_keep_rate: float | None = None,
        return_last_attn: bool = False,
    ) -> dict[str, Any]:
        """Normalised template and search crops (B, 3, S, S) -> OSTrack's output dict."""
        tokens, aux = self.backbone(
            z=template,
            x=search,
            ce_template_mask=ce_template_mask,
            ce_keep_rate=ce_keep_rate,
            return_last_attn=return_last_attn,
        )
        out = self.forward_head(tokens)
        out.update(aux)
        out["backbone_feat"] = tokens
        return out

    def forward_head(self, cat_feature: torch.Tensor, gt_score_map: torch.Tensor | None = None) -> dict[str, Any]:
        """The centre head on the last ``feat_len_s`` tokens (the search tokens) as a (B, C, h, w) map."""
        search = cat_feature[:, -self.feat_len_s :]
        batch, _, channels = search.shape
        feature_map = search.transpose(1, 2).reshape(batch, channels, self.feat_sz_s, self.feat_sz_s)
        score_map, bbox, size_map, offset_map = self.box_head(feature_map, gt_score_map)
        return {"pred_boxes": bbox.view(batch, 1, 4), "score_map": score_map, "size_map": size_map,
                "offset_map": offset_map}  # fmt: skip


def _init_vit(module: nn.Module) -> None:
    """timm's ViT initialisation (OSTrack's): truncated normal (std 0.02) linear weights, zero biases, unit norms."""
    if isinstance(module, nn.Linear):
        _trunc_normal(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


def build_ostrack(config: OSTrackConfig) -> OSTrack:
    """An OSTrack network of the given architecture in eval mode, initialised as OSTrack initialises its ViT
    (``pos_embed_z`` / ``pos_embed_x`` cut from the initialised ImageNet grid) and its head (Xavier)."""
    backbone = VisionTransformer(config)
    _trunc_normal(backbone.pos_embed)
    _trunc_normal(backbone.cls_token)
    backbone.apply(_init_vit)
    backbone.resize_pos_embed(config.template_size, config.search_size)
    head = CenterPredictor(config.embed_dim, config.head_channels, config.search_feat_size, config.stride)
    return OSTrack(backbone, head, config).eval()
