"""DiMP's target classifier (Bhat et al., "Learning Discriminative Model Prediction for Tracking", ICCV 2019).

Module and parameter names follow pytracking's ``LinearFilter`` (the ``classifier`` of DiMPnet) so that its
checkpoints load with ``strict=True``::

    feature_extractor     residual_basic_block (dimp18) / residual_bottleneck (dimp50): conv(s) + InstanceL2Norm
    filter_initializer    FilterInitializerLinear: filter_conv (3x3), PrRoIPool of the target box, mean over frames
    filter_optimizer      DiMPSteepestDescentGN: log_step_length, filter_reg, label_map_predictor,
                          target_mask_predictor.0, spatial_weight_predictor (1x1 convs over distance bins)

The optimizer minimises the DiMP discriminative loss by steepest descent with the Gauss-Newton step length; every
operation is differentiable, so the training objective backpropagates through the unrolled iterations into the
features, the initializer and the optimizer's own parameters.

Shapes: features (images, sequences, C, H, W), or 4-D (images, C, H, W) meaning a single sequence; boxes
(images, sequences, 4) or (images, 4) as x, y, w, h in crop pixels; filters (sequences, C, fH, fW); scores
(images, sequences, H + (fH+1) % 2, W + (fW+1) % 2).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ...errors import FusionAdapterError
from ...nn.layout import flatten_frames
from ...nn.normalization import InstanceL2Norm
from ...nn.prroi_pool import PrRoIPool2D
from ...nn.resnet import BasicBlock, Bottleneck

__all__ = [
    "DiMPSteepestDescentGN",
    "DistanceMap",
    "FilterInitializerLinear",
    "LinearFilter",
    "apply_feat_transpose",
    "apply_filter",
    "residual_basic_block",
    "residual_bottleneck",
]


def _as_5d(feat: torch.Tensor) -> torch.Tensor:
    """(images, C, H, W) is one sequence: -> (images, 1, C, H, W); 5-D input is returned as is."""
    if feat.dim() == 4:
        return feat.unsqueeze(1)
    if feat.dim() != 5:
        raise FusionAdapterError(f"features must be (images, [sequences,] C, H, W), got {tuple(feat.shape)}")
    return feat


def apply_filter(feat: torch.Tensor, filter: torch.Tensor) -> torch.Tensor:
    """Correlate each sequence's features with its own filter -> scores (images, sequences, oH, oW).

    feat (images, sequences, C, H, W) or (images, C, H, W); filter (sequences, C, fH, fW); padding fH//2, fW//2
    (plain torch conv2d, i.e. cross-correlation), so an even filter size gives one extra row/column.
    """
    feat = _as_5d(feat)
    num_images, num_sequences, channels, height, width = feat.shape
    if filter.dim() != 4 or filter.shape[0] != num_sequences or filter.shape[1] != channels:
        raise FusionAdapterError(
            f"filter must be (sequences={num_sequences}, C={channels}, fH, fW), got {tuple(filter.shape)}"
        )
    padding = (filter.shape[-2] // 2, filter.shape[-1] // 2)
    scores = F.conv2d(feat.reshape(num_images, num_sequences * channels, height, width), filter,
                      padding=padding, groups=num_sequences)
    return scores.reshape(num_images, num_sequences, scores.shape[-2], scores.shape[-1])


def apply_feat_transpose(feat: torch.Tensor, input: torch.Tensor, filter_ksz: int | Sequence[int]) -> torch.Tensor:
    """Adjoint of :func:`apply_filter` in the filter: maps score-shaped ``input`` to a filter (sequences, C, fH, fW).

    ``out[s, c, u, v] = sum_i sum_yx feat_padded[i, s, c, y + u, x + v] * input[i, s, y, x]``, i.e. the gradient of
    ``sum(apply_filter(feat, w) * input)`` with respect to ``w``; differentiable in both arguments.
    """
    feat = _as_5d(feat)
    num_images, num_sequences, channels, height, width = feat.shape
    ksz = (filter_ksz, filter_ksz) if isinstance(filter_ksz, int) else tuple(filter_ksz)
    input = input.reshape(num_images, num_sequences, input.shape[-2], input.shape[-1])
    padding = (ksz[0] // 2, ksz[1] // 2)
    # Batch over channels, correlate each sequence's (images) stack with the score maps as a grouped kernel.
    stacked = feat.permute(2, 1, 0, 3, 4).reshape(channels, num_sequences * num_images, height, width)
    kernel = input.permute(1, 0, 2, 3)  # (sequences, images, oH, oW)
    out = F.conv2d(stacked, kernel, padding=padding, groups=num_sequences)  # (C, sequences, fH, fW)
    if tuple(out.shape[-2:]) != ksz:
        raise FusionAdapterError(
            f"input of spatial size {tuple(input.shape[-2:])} is not the score map of a {ksz} filter"
        )
    return out.permute(1, 0, 2, 3).contiguous()


def _normal_init(module: nn.Module) -> None:
    """pytracking's head init: conv weights N(0, sqrt(2 / (k*k*out))), zero biases, BN weight 1 / bias 0."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            n = m.kernel_size[0] * m.kernel_size[1] * m.out_channels
            nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / n))
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def residual_basic_block(
    feature_dim: int = 256,
    num_blocks: int = 1,
    l2norm: bool = True,
    final_conv: bool = False,
    norm_scale: float = 1.0,
    out_dim: int | None = None,
) -> nn.Sequential:
    """DiMP-18's classification feature block: ``num_blocks`` BasicBlocks, optional 3x3 conv, InstanceL2Norm.

    Keys ``0..n-1`` (BasicBlock conv1/bn1/conv2/bn2), ``n`` (final conv weight, no bias), then the parameter-free norm.
    """
    out_dim = feature_dim if out_dim is None else out_dim
    if num_blocks > 0 and not final_conv and out_dim != feature_dim:
        raise FusionAdapterError("a BasicBlock cannot change the channel count; use final_conv=True to reach out_dim")
    layers: list[nn.Module] = [BasicBlock(feature_dim, feature_dim) for _ in range(num_blocks)]
    if final_conv:
        layers.append(nn.Conv2d(feature_dim, out_dim, kernel_size=3, padding=1, bias=False))
    if l2norm:
        layers.append(InstanceL2Norm(scale=norm_scale))
    return nn.Sequential(*layers)


def residual_bottleneck(
    feature_dim: int = 256,
    num_blocks: int = 1,
    l2norm: bool = True,
    final_conv: bool = False,
    norm_scale: float = 1.0,
    out_dim: int | None = None,
    input_dim: int | None = None,
) -> nn.Sequential:
    """DiMP-50's classification feature block: Bottlenecks on ``4*feature_dim`` channels, optional 3x3 conv, norm.

    With ``num_blocks=0, final_conv=True`` (dimp50) it is ``0`` = Conv2d(4*feature_dim -> out_dim, 3x3, no bias) and
    the parameter-free InstanceL2Norm.
    """
    out_dim = feature_dim if out_dim is None else out_dim
    input_dim = 4 * feature_dim if input_dim is None else input_dim
    if num_blocks > 0 and input_dim != 4 * feature_dim:
        raise FusionAdapterError(
            f"Bottleneck blocks need input_dim == 4*feature_dim, got {input_dim} and {feature_dim}"
        )
    if num_blocks > 0 and not final_conv and out_dim != 4 * feature_dim:
        raise FusionAdapterError("a Bottleneck cannot change the channel count; use final_conv=True to reach out_dim")
    layers: list[nn.Module] = [Bottleneck(input_dim, feature_dim) for _ in range(num_blocks)]
    if final_conv:
        layers.append(nn.Conv2d(input_dim, out_dim, kernel_size=3, padding=1, bias=False))
    if l2norm:
        layers.append(InstanceL2Norm(scale=norm_scale))
    return nn.Sequential(*layers)


class FilterInitializerLinear(nn.Module):
    """Initial filter: a 3x3 conv on the train features, PrRoIPool of each target box, mean over the frames."""

    def __init__(
        self,
        filter_size: int = 1,
        feature_dim: int = 256,
        feature_stride: int = 16,
        pool_square: bool = False,
        filter_norm: bool = True,
        conv_ksz: int = 3,
        init_weights: str = "default",
    ) -> None:
        super().__init__()
        self.filter_size = filter_size
        self.filter_conv = nn.Conv2d(feature_dim, feature_dim, kernel_size=conv_ksz, padding=conv_ksz // 2)
        self.filter_pool = PrRoIPool2D(filter_size, filter_size, 1 / feature_stride)
        self.filter_norm = filter_norm
        self.pool_square = pool_square
        if init_weights == "default":
            _normal_init(self)
        elif init_weights == "zero":
            nn.init.zeros_(self.filter_conv.weight)
            nn.init.zeros_(self.filter_conv.bias)
        else:
            raise FusionAdapterError(f"unknown init_weights {init_weights!r}; choose 'default' or 'zero'")

    def pool_targets(self, feat: torch.Tensor, bb: torch.Tensor) -> torch.Tensor:
        """Pooled target features (images*sequences, C, fs, fs), rows frame-major, before the mean over frames."""
        feat = _as_5d(feat)
        x = self.filter_conv(feat.reshape(-1, *feat.shape[-3:]))
        boxes = bb.reshape(-1, 4)
        xy, wh = boxes[:, :2], boxes[:, 2:4]
        if self.pool_square:  # a square of the same area around the box centre
            side = wh.prod(dim=1, keepdim=True).sqrt()
            xy, wh = xy + wh / 2 - side / 2, side.expand(-1, 2)
        index = torch.arange(boxes.shape[0], dtype=boxes.dtype, device=boxes.device).reshape(-1, 1)
        return self.filter_pool(x, torch.cat((index, xy, xy + wh), dim=1))

    def forward(self, feat: torch.Tensor, bb: torch.Tensor) -> torch.Tensor:
        """Features (images, sequences, C, H, W) and boxes (images, sequences, 4) -> filter (sequences, C, fs, fs)."""
        feat = _as_5d(feat)
        num_images, num_sequences = feat.shape[:2]
        pooled = self.pool_targets(feat, bb)
        weights = pooled.reshape(num_images, num_sequences, *pooled.shape[-3:]).mean(dim=0)
        if self.filter_norm:
            weights = weights / (weights.shape[1] * weights.shape[2] * weights.shape[3])
        return weights


class DistanceMap(nn.Module):
    """Distance of each output cell to a centre, encoded as triangular bins (the last bin is open-ended)."""

    def __init__(self, num_bins: int, bin_displacement: float = 1.0) -> None:
        super().__init__()
        self.num_bins = num_bins
        self.bin_displacement = bin_displacement

    def forward(self, center: torch.Tensor, output_sz: Sequence[int]) -> torch.Tensor:
        """Centres (N, 2) as (row, col) in cells -> (N, num_bins, oH, oW)."""
        kwargs = {"dtype": center.dtype, "device": center.device}
        bin_centers = torch.arange(self.num_bins, **kwargs).view(1, -1, 1, 1)
        k0 = torch.arange(output_sz[0], **kwargs).view(1, 1, -1, 1)
        k1 = torch.arange(output_sz[1], **kwargs).view(1, 1, 1, -1)
        d0 = k0 - center[:, 0].view(-1, 1, 1, 1)
        d1 = k1 - center[:, 1].view(-1, 1, 1, 1)
        dist = torch.sqrt(d0 * d0 + d1 * d1)
        bin_diff = dist / self.bin_displacement - bin_centers
        return torch.cat((F.relu(1.0 - bin_diff[:, :-1].abs()), (1.0 + bin_diff[:, -1:]).clamp(0, 1)), dim=1)


def _leaky_relu_par(x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Score activation: slope (1+a)/2 -/+ (1-a)/2, i.e. identity where the mask a is 1 and |x|-like where 0."""
    return (1.0 - a) / 2.0 * x.abs() + (1.0 + a) / 2.0 * x


def _leaky_relu_par_deriv(x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Derivative of :func:`_leaky_relu_par` in x (the sign is taken of the detached scores)."""
    return (1.0 - a) / 2.0 * torch.sign(x.detach()) + (1.0 + a) / 2.0


class DiMPSteepestDescentGN(nn.Module):
    """DiMP's filter optimizer: steepest descent on the learned discriminative loss, Gauss-Newton step length.

    The label y, target mask m and spatial weight v are 1x1 convs over the distance-bin encoding of the distance to
    the target centre; the regularisation is ``max(filter_reg^2, min_filter_reg^2)`` and the step factor
    ``exp(log_step_length)``.
    """

    def __init__(
        self,
        num_iter: int = 1,
        feat_stride: int = 16,
        init_step_length: float = 1.0,
        init_filter_reg: float = 1e-2,
        init_gauss_sigma: float = 1.0,
        num_dist_bins: int = 5,
        bin_displacement: float = 1.0,
        mask_init_factor: float = 4.0,
        score_act: str = "relu",
        act_param: float | None = None,
        min_filter_reg: float = 1e-3,
        mask_act: str = "sigmoid",
        detach_length: float = float("inf"),
        alpha_eps: float = 0.0,
    ) -> None:
        super().__init__()
        if score_act != "relu":
            raise FusionAdapterError(
                f"only score_act='relu' (DiMP's parametric leaky ReLU) is supported, got {score_act!r}"
            )
        if mask_act not in ("sigmoid", "linear"):
            raise FusionAdapterError(f"mask_act must be 'sigmoid' or 'linear', got {mask_act!r}")
        self.num_iter = num_iter
        self.feat_stride = feat_stride
        self.log_step_length = nn.Parameter(math.log(init_step_length) * torch.ones(1))
        self.filter_reg = nn.Parameter(init_filter_reg * torch.ones(1))
        self.distance_map = DistanceMap(num_dist_bins, bin_displacement)
        self.min_filter_reg = min_filter_reg
        self.detach_length = detach_length
        self.alpha_eps = alpha_eps
        self.score_act = score_act
        self.act_param = act_param
        self.mask_act = mask_act

        d = torch.arange(num_dist_bins, dtype=torch.float32).reshape(1, -1, 1, 1) * bin_displacement
        if init_gauss_sigma == 0:
            init_gauss = torch.zeros_like(d)
            init_gauss[0, 0, 0, 0] = 1
        else:
            init_gauss = torch.exp(-0.5 * (d / init_gauss_sigma) ** 2)
        self.label_map_predictor = nn.Conv2d(num_dist_bins, 1, kernel_size=1, bias=False)
        mask_layers: list[nn.Module] = [nn.Conv2d(num_dist_bins, 1, kernel_size=1, bias=False)]
        init_bias = 0.0
        if mask_act == "sigmoid":
            mask_layers.append(nn.Sigmoid())
        else:
            init_bias = 0.5
        self.target_mask_predictor = nn.Sequential(*mask_layers)
        self.spatial_weight_predictor = nn.Conv2d(num_dist_bins, 1, kernel_size=1, bias=False)
        with torch.no_grad():
            self.label_map_predictor.weight.copy_(init_gauss - init_gauss.min())
            self.target_mask_predictor[0].weight.copy_(mask_init_factor * torch.tanh(2.0 - d) + init_bias)
            self.spatial_weight_predictor.weight.fill_(1.0)

    def label_function(
        self, bb: torch.Tensor, num_images: int, num_sequences: int, filter_sz: Sequence[int],
        output_sz: Sequence[int],
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(dist_map (N, bins, oH, oW), label y, mask m, spatial weight v each (images, sequences, oH, oW)).

        The target centre in cells is ``(x + w/2, y + h/2) / feat_stride`` as (row, col), shifted by -0.5 for odd
        filter sizes.
        """
        offset = bb.new_tensor([filter_sz[0] % 2, filter_sz[1] % 2]) / 2.0
        center = ((bb[..., :2] + bb[..., 2:] / 2) / self.feat_stride).reshape(-1, 2).flip((1,)) - offset
        dist_map = self.distance_map(center, output_sz)
        shape = (num_images, num_sequences, *dist_map.shape[-2:])
        label_map = self.label_map_predictor(dist_map).reshape(shape)
        target_mask = self.target_mask_predictor(dist_map).reshape(shape)
        spatial_weight = self.spatial_weight_predictor(dist_map).reshape(shape)
        return dist_map, label_map, target_mask, spatial_weight

    def forward(
        self,
        weights: torch.Tensor,
        feat: torch.Tensor,
        bb: torch.Tensor,
        sample_weight: torch.Tensor | float | None = None,
        num_iter: int | None = None,
        compute_losses: bool = True,
    ) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """Run ``num_iter`` (default ``self.num_iter``) steps from filter ``weights`` (sequences, C, fH, fW).

        feat (images, sequences, C, H, W) or 4-D for one sequence; bb (images, sequences, 4) or (images, 4);
        sample_weight: per-image weights (images,) or (images, sequences) (square-rooted inside), default 1/images.
        Returns (final filter, [initial filter, *each update], losses): losses (0-dim tensors) before every step
        plus the final one when ``compute_losses``, else an empty list.
        """
        num_iter = self.num_iter if num_iter is None else num_iter
        feat = _as_5d(feat)
        num_images, num_sequences = feat.shape[:2]
        filter_sz = (weights.shape[-2], weights.shape[-1])
        output_sz = (feat.shape[-2] + (filter_sz[0] + 1) % 2, feat.shape[-1] + (filter_sz[1] + 1) % 2)

        step_length_factor = torch.exp(self.log_step_length)
        reg_weight = (self.filter_reg * self.filter_reg).clamp(min=self.min_filter_reg**2)

        _, label_map, target_mask, spatial_weight = self.label_function(
            bb, num_images, num_sequences, filter_sz, output_sz
        )
        if sample_weight is None:
            sample_weight = math.sqrt(1.0 / num_images) * spatial_weight
        elif isinstance(sample_weight, torch.Tensor):
            sample_weight = sample_weight.sqrt().reshape(num_images, num_sequences, 1, 1) * spatial_weight
        else:
            sample_weight = math.sqrt(float(sample_weight)) * spatial_weight

        backprop_through_learning = self.detach_length > 0
        weight_iterates = [weights]
        losses: list[torch.Tensor] = []
        for i in range(num_iter):
            if not backprop_through_learning or (i > 0 and i % self.detach_length == 0):
                weights = weights.detach()

            scores = apply_filter(feat, weights)
            scores_act = _leaky_relu_par(scores, target_mask)
            score_mask = _leaky_relu_par_deriv(scores, target_mask)
            residuals = sample_weight * (scores_act - label_map)
            if compute_losses:
                losses.append(self._loss(residuals, weights, reg_weight, num_sequences))

            residuals_mapped = score_mask * (sample_weight * residuals)
            weights_grad = apply_feat_transpose(feat, residuals_mapped, filter_sz) + reg_weight * weights

            # Gauss-Newton step length: |g|^2 / (|J g|^2 + reg |g|^2) per sequence.
            scores_grad = sample_weight * (score_mask * apply_filter(feat, weights_grad))
            alpha_num = (weights_grad * weights_grad).sum(dim=(1, 2, 3))
            alpha_den = (
                (scores_grad * scores_grad).reshape(num_images, num_sequences, -1).sum(dim=(0, 2))
                + (reg_weight + self.alpha_eps) * alpha_num
            ).clamp(min=1e-8)
            alpha = alpha_num / alpha_den
            weights = weights - (step_length_factor * alpha.reshape(-1, 1, 1, 1)) * weights_grad
            weight_iterates.append(weights)

        if compute_losses:
            scores_act = _leaky_relu_par(apply_filter(feat, weights), target_mask)
            losses.append(self._loss(sample_weight * (scores_act - label_map), weights, reg_weight, num_sequences))
        return weights, weight_iterates, losses

    @staticmethod
    def _loss(residuals: torch.Tensor, weights: torch.Tensor, reg_weight: torch.Tensor, num_sequences: int
              ) -> torch.Tensor:
        return ((residuals * residuals).sum() + reg_weight.reshape(()) * (weights * weights).sum()) / num_sequences


class LinearFilter(nn.Module):
    """DiMP's target classifier: a feature block, an initial filter, its optimizer; scores by correlation."""

    def __init__(
        self,
        filter_size: int,
        filter_initializer: nn.Module,
        filter_optimizer: nn.Module | None = None,
        feature_extractor: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.filter_size = filter_size
        self.filter_initializer = filter_initializer
        self.filter_optimizer = filter_optimizer
        self.feature_extractor = feature_extractor
        if feature_extractor is not None:
            _normal_init(feature_extractor)

    def forward(
        self, train_feat: torch.Tensor, test_feat: torch.Tensor, train_bb: torch.Tensor, *args, **kwargs
    ) -> list[torch.Tensor]:
        """Training pass: backbone features (frames*seqs, C, H, W) frame-major (or 5-D), boxes (frames, seqs, 4)
        -> the test scores (test frames, seqs, oH, oW) of every filter iterate (initial one first)."""
        if train_bb.dim() != 3:
            raise FusionAdapterError(f"train_bb must be (frames, sequences, 4), got {tuple(train_bb.shape)}")
        num_sequences = train_bb.shape[1]
        train_feat, test_feat = flatten_frames(train_feat), flatten_frames(test_feat)
        train_feat = self.extract_classification_feat(train_feat, num_sequences)
        test_feat = self.extract_classification_feat(test_feat, num_sequences)
        _, filter_iterates, _ = self.get_filter(train_feat, train_bb, *args, **kwargs)
        return [self.classify(f, test_feat) for f in filter_iterates]

    def extract_classification_feat(self, feat: torch.Tensor, num_sequences: int | None = None) -> torch.Tensor:
        """Backbone features (N, C, H, W) -> classification features; (N/S, S, d, H, W) given S sequences."""
        out = feat if self.feature_extractor is None else self.feature_extractor(feat)
        if num_sequences is None:
            return out
        return out.reshape(-1, num_sequences, *out.shape[-3:])

    def classify(self, weights: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        """Target scores (images, sequences, oH, oW) of the filter on classification features."""
        return apply_filter(feat, weights)

    def get_filter(
        self, feat: torch.Tensor, bb: torch.Tensor, *args, **kwargs
    ) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor] | None]:
        """(final filter, all iterates, losses) from classification features and target boxes.

        Extra arguments go to the optimizer (``sample_weight=``, ``num_iter=``, ``compute_losses=``).
        """
        weights = self.filter_initializer(feat, bb)
        if self.filter_optimizer is None:
            return weights, [weights], None
        return self.filter_optimizer(weights, feat, bb, *args, **kwargs)
