"""ATOM's online tracking procedure behind ``initialize(image, box)`` / ``track(image) -> (box, score)``.

The checkpoint holds the IoU-Net only: ATOM's target classifier is learnt online, on the frames being tracked. It
is a factorised convolution: a 1x1 projection ``P`` (``compressed_dim`` x C) of the backbone's ``layer3``, then a
``filter_size`` x ``filter_size`` filter ``f`` correlated with the projected map ('same' padding ``filter_size // 2``,
cropped to the feature grid as pytracking's ``mode='same'`` does for even filters). Score cell j is centred at
sample coordinate ``(j + (filter_size % 2) / 2) * stride``, the same convention as the Gaussian labels (a target at
the sample centre peaks at cell ``feature_sz / 2`` for an even filter) and as the DiMP tracker.

Features: ``layer3`` comes from ``net.feature_extractor`` (the module the fusion adapter hooks, so it is fused when
an adapter is attached; ``layer2`` and ``layer3`` are always requested together) and is normalised per sample with
``normalize_power`` p = 2: divided by ``(sum |x|^p / (C * H * W) + 1e-10)^(1/p)``, i.e. to unit RMS (pytracking's
``FeatureBase.get_feature``). The IoU-Net reads the same call's layer2 / layer3 unnormalised.

First frame: one patch of ``expansion_factor`` times the sample size is cut around the target and augmented
(:mod:`..common.augmentation`: identity, four relative shifts of 0.6, flip, five blurs, twelve rotations; flip, blurs
and rotations also shifted uniformly within +-1/6 of the sample: ``random_shift_factor`` 1/3), the backbone runs once on
all crops and seven feature-dropout copies (p = 0.2) of the identity sample's normalised features are appended (30
samples, equal weights). Labels are Gaussians of sigma ``output_sigma_factor * sqrt(target area in cells)`` at each
sample's target centre. ``P`` (N(0, 1/sqrt(C))) and ``f`` (N(0, 1/numel)) are drawn from the tracker's generator
and learnt jointly by Gauss-Newton (:class:`..common.optimization.GaussNewtonCG`: ``init_GN_iter`` = 6 linearisations
of ``init_CG_iter // init_GN_iter`` = 10 CG steps) on the residuals

    sqrt(w_i) * (act(f * (P x_i)) - y_i),   sqrt(filter_reg) * f,   sqrt(projection_reg) * P

with ``act`` the ``response_activation`` ('mlu', 0.05): ``elu(leaky_relu(s, 1 / 0.05), 0.05)``, the identity for
s >= 0 and ``0.05 * (exp(20 s) - 1)`` below (slope 1 at 0, bounded by -0.05). As pytracking's
``FactorizedConvProblem``, CG is preconditioned by the diagonal ``(filter_reg, projection_reg)`` (each block divided
by its regulariser) and this joint solve uses Fletcher-Reeves without a kept direction (pytracking's
``GaussNewtonCG`` defaults). ``P`` is then fixed for the sequence, so the sample memory holds *projected* samples
(``compressed_dim`` channels, already fused: no image is ever needed again) with their labels; the initial samples
enter it re-projected with the learnt ``P``. ``init_losses`` records the joint loss at every linearisation and after
the last step; the IoU-Net's modulation vector comes from the identity sample's layer2 / layer3 and the target box.

Every frame: a square sample of ``target_scale * image_sample_size`` pixels around the target is resampled to
``image_sample_size``, features and projection run once, ``f`` scores it (no activation at test time, as pytracking)
and the score map is upsampled to one value per sample pixel (pytracking interpolates in the Fourier domain; here a
bicubic resampling of the periodically extended map, so the border wraps as a Fourier interpolation would) and
localised (:mod:`..common.localization` in sample pixels: normal / hard_negative / uncertain / not_found). Unless the
target was not found the position moves to the peak and the IoU-Net refines position and size
(:mod:`..common.iou_refine`). Normal and hard-negative frames enter the memory (capacity ``sample_memory_size`` 250,
``learning_rate`` 0.01, hard negatives 0.02, initial samples keeping ``init_samples_minimum_weight`` 0.25), labelled
at the final position. The filter alone is then re-optimised (:class:`..common.optimization.ConjugateGradient`, one
linearisation, Polak-Ribiere as ``fletcher_reeves=False``, forget factor ``(1 - learning_rate) ^ CG_forgetting_rate``
or 0 for None) with ``hard_negative_CG_iter`` steps after a hard negative, else ``CG_iter`` steps every
``train_skipping`` frames (frames 11, 21, ...), whatever the frame's flag, as pytracking does.

Defaults are pytracking's ``parameter/atom/default.py``: sample size 18 * 16 = 288 (None = the network's crop size,
which is 288 for ``atom`` and 160 for ``atom_tiny``), search area 5, no border mode (= 'replicate'), and the values
above. Deviations: samples are cut at the continuous target position (pytracking
rounds it); bicubic instead of Fourier score upsampling; the common memory renormalises the weights exactly to 1
after enforcing the initial samples' minimum (pytracking's rule leaves them slightly off); only the 'randn'
initialisations and the 'none' projection activation are implemented. The ATOM file has no ``precond_data_param`` /
``precond_reg_param`` (those are ECO's); ATOM's only preconditioner is the regulariser diagonal above. As the DiMP
tracker, this one keeps the target scale within pytracking's scale bounds and the box within the image after the
IoU-Net, keeps the classifier's position when the IoU-Net keeps no box (pytracking would fall back to a stale IoU-Net
position), and keeps the position within ``target_inside_ratio`` of the image.

Randomness (augmentation shifts, feature dropout, the initial ``P`` and ``f``, IoU proposal jitter) comes from a
generator seeded with ``seed`` at ``initialize``: a sequence tracks identically every time, and a fused network
inside ``fused.disabled()`` tracks bit-identically to the plain network. The solvers take gradients with
``torch.enable_grad()`` locally; ``torch.inference_mode()`` cannot allow them and is refused. Images are HxWx3 uint8
RGB numpy arrays (grayscale and RGBA converted); boxes are x, y, w, h in pixels, continuous coordinates. After each
``track`` call ``search_area_box`` holds the searched region (x, y, w, h), ``last_flag`` the localisation outcome,
``last_scores`` the upsampled score map and ``filter_update_frames`` the frames at which the filter was optimised.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...binding import IMAGENET
from ...errors import FusionAdapterError
from ..common.augmentation import ATOM_AUGMENTATION, AugmentationParams
from ..common.memory import SampleMemory
from ..common.online import OnlineTracker
from ..common.optimization import ConjugateGradient, GaussNewtonCG
from ..common.params import OnlineTrackerParams
from ..common.patches import Patch
from .network import CLASSIFICATION_LAYER

__all__ = [
    "RESPONSE_ACTIVATIONS",
    "ATOMTracker",
    "ATOMTrackerParams",
    "conv_same",
    "create_atom_tracker",
    "gaussian_labels",
    "normalize_features",
    "upsample_scores",
]

RESPONSE_ACTIVATIONS = ("none", "relu", "elu", "mlu")
_UPSAMPLE_PAD = 2  # cells of periodic extension around the score map (bicubic support)


@dataclass
class ATOMTrackerParams(OnlineTrackerParams):
    """Online-tracking settings (defaults = pytracking's ATOM ``default`` parameter file; see the module docstring).

    The sampling, memory, localisation and IoU-Net settings are :class:`..common.params.OnlineTrackerParams`;
    ``image_sample_size`` None means the network's crop size (288 for atom, 160 for atom_tiny).
    ``response_activation`` is 'none', 'relu', 'elu' or ('mlu', min value) as in pytracking.
    """

    augmentation: AugmentationParams = ATOM_AUGMENTATION
    train_skipping: int = 10
    sample_memory_size: int = 250
    # Features and the online classifier.
    normalize_power: float | None = 2.0
    compressed_dim: int = 64
    filter_size: int = 4
    filter_reg: float = 0.1
    projection_reg: float = 1e-4
    output_sigma_factor: float = 0.25
    response_activation: str | tuple[str, float] = ("mlu", 0.05)
    update_projection_matrix: bool = True
    init_CG_iter: int = 60
    init_GN_iter: int = 6
    post_init_CG_iter: int = 0
    CG_iter: int = 5
    hard_negative_CG_iter: int = 5
    fletcher_reeves: bool = False
    standard_alpha: bool = True
    CG_forgetting_rate: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _activation(self.response_activation)  # validates
        if self.normalize_power is not None and not self.normalize_power > 0:
            raise FusionAdapterError(f"normalize_power must be > 0 or None, got {self.normalize_power}")
        if self.compressed_dim < 1 or self.filter_size < 1:
            raise FusionAdapterError(
                f"compressed_dim and filter_size must be >= 1, got {self.compressed_dim} and {self.filter_size}"
            )
        if not (self.filter_reg > 0 and self.projection_reg > 0 and self.output_sigma_factor > 0):
            raise FusionAdapterError("filter_reg, projection_reg and output_sigma_factor must be > 0")
        counts = (self.init_CG_iter, self.post_init_CG_iter, self.CG_iter, self.hard_negative_CG_iter)
        if min(counts) < 0 or self.init_GN_iter < 1:
            raise FusionAdapterError("CG iteration counts must be >= 0 and init_GN_iter >= 1")
        if self.CG_forgetting_rate is not None and not self.CG_forgetting_rate > 0:
            raise FusionAdapterError(f"CG_forgetting_rate must be > 0 or None, got {self.CG_forgetting_rate}")

    @property
    def direction_forget_factor(self) -> float:
        """The filter CG's forget factor for its kept direction: 0 (restart every run) when CG_forgetting_rate is
        None, else ``(1 - learning_rate) ** CG_forgetting_rate`` (pytracking's rule)."""
        if self.CG_forgetting_rate is None or self.learning_rate >= 1:
            return 0.0
        return (1.0 - self.learning_rate) ** self.CG_forgetting_rate


# ---------------------------------------------------------------------------------------------------- pieces
def _activation(spec: str | Sequence[Any]) -> Callable[[Tensor], Tensor]:
    """The response activation pytracking's ATOM names 'none', 'relu', 'elu' or ('mlu', a)."""
    if isinstance(spec, str):
        name, param = spec, None
    else:
        try:
            name, param = spec
        except (TypeError, ValueError):
            raise FusionAdapterError(f"response_activation must be a name or (name, parameter), got {spec!r}") from None
    if name not in RESPONSE_ACTIVATIONS:
        raise FusionAdapterError(f"response_activation must be one of {RESPONSE_ACTIVATIONS}, got {name!r}")
    if name == "none":
        return lambda s: s
    if name == "relu":
        return F.relu
    if name == "elu":
        return F.elu
    if param is None or not float(param) > 0:
        raise FusionAdapterError(f"the 'mlu' activation needs a positive parameter, as ('mlu', 0.05); got {spec!r}")
    a = float(param)
    return lambda s: F.elu(F.leaky_relu(s, 1.0 / a), a)


def normalize_features(feat: Tensor, power: float | None) -> Tensor:
    """Per-sample normalisation of (N, C, H, W) features: ``x / (mean |x|^power + 1e-10)^(1/power)`` (pytracking's
    ``normalize_power``; 2 gives unit RMS). None returns the features unchanged."""
    if power is None:
        return feat
    norm = (feat.abs().pow(power).flatten(1).mean(1) + 1e-10).pow(1.0 / power)
    return feat / norm.view(-1, 1, 1, 1)


def conv_same(feat: Tensor, filt: Tensor) -> Tensor:
    """Correlate (N, C, H, W) with filters (K, C, kh, kw), padding k // 2, cropped to H x W (pytracking's 'same')."""
    kh, kw = filt.shape[-2:]
    out = F.conv2d(feat, filt, padding=(kh // 2, kw // 2))
    return out[..., : feat.shape[-2], : feat.shape[-1]]


def gaussian_labels(centers: Tensor, size: tuple[int, int], sigma: float) -> Tensor:
    """Gaussian maps (N, 1, h, w) peaking at ``centers`` (N, 2) given as (x, y) in cell coordinates."""
    centers = centers.to(torch.float32)
    rows = torch.arange(size[0], dtype=torch.float32, device=centers.device)
    cols = torch.arange(size[1], dtype=torch.float32, device=centers.device)
    gy = torch.exp(-0.5 * ((rows.view(1, -1) - centers[:, 1:2]) / sigma) ** 2)
    gx = torch.exp(-0.5 * ((cols.view(1, -1) - centers[:, 0:1]) / sigma) ** 2)
    return (gy[:, :, None] * gx[:, None, :]).unsqueeze(1)


def upsample_scores(scores: Tensor, stride: int, offset: float, size: tuple[int, int]) -> Tensor:
    """A score map (h, w) whose cell j sits at ``(j + offset) * stride`` resampled to one value per sample pixel
    (``size`` = (H, W)): pixel i gets the value at coordinate i, bicubically from the periodically extended map."""
    pad = _UPSAMPLE_PAD
    padded = F.pad(scores.reshape(1, 1, *scores.shape[-2:]), (pad, pad, pad, pad), mode="circular")
    hp, wp = padded.shape[-2:]

    def axis(n: int, length: int) -> Tensor:
        index = torch.arange(n, dtype=torch.float32, device=scores.device) / stride - offset + pad
        return index / (length - 1) * 2 - 1

    gy, gx = axis(size[0], hp), axis(size[1], wp)
    grid = torch.stack(torch.broadcast_tensors(gx.view(1, -1), gy.view(-1, 1)), dim=-1).unsqueeze(0)
    return F.grid_sample(padded, grid.to(padded.dtype), mode="bicubic", align_corners=True)[0, 0]


# ---------------------------------------------------------------------------------------------------- tracker
class ATOMTracker(OnlineTracker):
    """Single-object online tracker for a (plain or fused) ATOM network; see the module docstring."""

    params_class = ATOMTrackerParams
    family = "ATOM"
    network_attributes = ("feature_extractor", "bb_regressor", "bb_regressor_layer")
    gradient_steps = "learns its classifier with Gauss-Newton / conjugate gradient and refines boxes by gradient ascent"

    def __init__(self, net: nn.Module, params: ATOMTrackerParams | None = None, **overrides: Any) -> None:
        super().__init__(net, params, **overrides)
        self.layers = sorted({*self.inner.bb_regressor_layer, CLASSIFICATION_LAYER})
        self.filter_size = int(self.params.filter_size)
        self.activation = _activation(self.params.response_activation)

    # ------------------------------------------------------------------ network
    def _features(self, patches: Tensor) -> dict[str, Tensor]:
        """Backbone layers (layer2 and layer3, fused where an adapter is attached) of 0..255 patches (N, 3, S, S)."""
        self.num_feature_extractions += 1
        return self.inner.extract_features(IMAGENET.stacked(patches / 255.0), self.layers)

    def _classification_features(self, backbone: dict[str, Tensor]) -> Tensor:
        """The normalised layer3 the classifier reads (not yet projected)."""
        return normalize_features(backbone[CLASSIFICATION_LAYER], self.params.normalize_power)

    def _project(self, feat: Tensor) -> Tensor:
        """The 1x1 projection to ``compressed_dim`` channels."""
        return F.conv2d(feat, self.projection)

    def _scores(self, test_x: Tensor) -> Tensor:
        """The filter's raw score map (h, w) on one projected sample."""
        return conv_same(test_x, self.filter)[0, 0]

    # ------------------------------------------------------------------ geometry
    def _cell_offset(self) -> float:
        """Score cell j is centred at sample coordinate (j + offset) * stride (the label convention)."""
        return (self.filter_size % 2) / 2

    def _score_grid(self) -> tuple[float, float]:
        return 1.0, 0.0  # localisation runs on the score map upsampled to one value per sample pixel

    def _sample_to_cells(self, xy: Tensor) -> Tensor:
        """Sample coordinates (..., 2) as score-cell coordinates."""
        return xy / self.stride - self._cell_offset()

    # ------------------------------------------------------------------ learning
    def _joint_residuals(self, x: Tensor, y: Tensor, weights: Tensor) -> Callable[[list[Tensor]], list[Tensor]]:
        """Residuals of the first frame's joint problem over [filter, projection] (see the module docstring)."""
        sqrt_w = weights.sqrt().view(-1, 1, 1, 1)
        reg_f, reg_p = math.sqrt(self.params.filter_reg), math.sqrt(self.params.projection_reg)

        def residuals(params: list[Tensor]) -> list[Tensor]:
            filt, proj = params
            scores = self.activation(conv_same(F.conv2d(x, proj), filt))
            return [sqrt_w * (scores - y), reg_f * filt, reg_p * proj]

        return residuals

    def _filter_residuals(self, params: list[Tensor]) -> list[Tensor]:
        """Residuals of the filter over the memory's projected samples, labels and weights."""
        assert self.memory is not None and self.memory.labels is not None
        feats = self.memory.features
        weights = self.memory.weights.to(device=feats.device, dtype=feats.dtype)
        scores = self.activation(conv_same(feats, params[0]))
        return [weights.sqrt().view(-1, 1, 1, 1) * (scores - self.memory.labels),
                math.sqrt(self.params.filter_reg) * params[0]]

    def _learn_initial_classifier(self, x: Tensor, y: Tensor, boxes: Tensor) -> None:
        """Draw P and f, solve the joint problem (or the filter alone), fill the memory with projected samples."""
        p = self.params
        channels = x.shape[1]
        proj = torch.randn(p.compressed_dim, channels, 1, 1, generator=self.generator) / math.sqrt(channels)
        filt = torch.randn(1, p.compressed_dim, self.filter_size, self.filter_size, generator=self.generator)
        self.projection = proj.to(device=x.device, dtype=x.dtype)
        self.filter = (filt / filt.numel()).to(device=x.device, dtype=x.dtype)
        weights = torch.full((x.shape[0],), 1.0 / x.shape[0], device=x.device, dtype=x.dtype)
        self.init_losses = torch.empty(0)
        if p.update_projection_matrix:
            diag = (p.filter_reg, p.projection_reg)
            joint = GaussNewtonCG(self._joint_residuals(x, y, weights), [self.filter, self.projection],
                                  fletcher_reeves=True, standard_alpha=True, direction_forget_factor=0.0,
                                  preconditioner=lambda r: [r[0] / diag[0], r[1] / diag[1]])
            self.init_losses = joint.run(p.init_CG_iter // p.init_GN_iter, p.init_GN_iter)
        with torch.no_grad():
            projected = self._project(x)
        self.memory = SampleMemory(max(p.sample_memory_size, x.shape[0]), p.learning_rate,
                                   p.init_samples_minimum_weight)
        self.memory.initialize(projected, boxes, y)
        self.filter_optimizer = ConjugateGradient(
            self._filter_residuals, [self.filter], fletcher_reeves=p.fletcher_reeves, standard_alpha=p.standard_alpha,
            direction_forget_factor=p.direction_forget_factor,
        )
        if not p.update_projection_matrix and p.init_CG_iter > 0:
            self.init_losses = self.filter_optimizer.run(p.init_CG_iter)
        if p.post_init_CG_iter > 0:
            self.filter_optimizer.run(p.post_init_CG_iter)
        if not p.update_classifier:
            self.memory = None

    # ------------------------------------------------------------------ protocol
    def initialize(self, image: np.ndarray, box: Sequence[float]) -> None:
        """Start tracking the object in ``box`` (x, y, w, h) of the first frame."""
        tensor = self._start(image, box)
        # Label sigma: output_sigma_factor times the square root of the target's area in feature cells.
        self.sigma = self.params.output_sigma_factor * math.sqrt(float((self.base_target_sz / self.stride).prod()))
        self.num_feature_extractions = 0
        self.last_scores: Tensor | None = None
        samples = self._initial_samples(tensor)
        with torch.no_grad():
            backbone = self._features(samples.images)
            x = samples.with_dropout(self._classification_features(backbone), self._augmentation(), self.generator)
        boxes = samples.boxes.to(self.device)
        labels = gaussian_labels(self._sample_to_cells(samples.centers), (self.feature_sz, self.feature_sz), self.sigma)
        self._learn_initial_classifier(x, labels.to(device=x.device, dtype=x.dtype), boxes)
        self._learn_iou_modulation(backbone, samples)

    def track(self, image: np.ndarray) -> tuple[list[float], float]:
        """Locate the target in the next frame; returns (box x, y, w, h, peak score)."""
        patch = self._search_patch(image)
        with torch.no_grad():
            backbone = self._features(patch.image)
            test_x = self._project(self._classification_features(backbone))
            raw = self._scores(test_x)
            scores = upsample_scores(raw.float().cpu(), self.stride, self._cell_offset(),
                                     (self.sample_size, self.sample_size))
        self.last_scores = scores
        result = self._locate(scores, patch, backbone)
        if self.params.update_classifier:
            self._update_classifier(test_x, patch, result.flag)
        return [float(v) for v in self._target_box()], result.max_score

    # ------------------------------------------------------------------ steps
    def _update_classifier(self, test_x: Tensor, patch: Patch, flag: str) -> None:
        """Store the frame's sample (normal and hard-negative frames) and run the filter CG when it is due."""
        p = self.params
        assert self.memory is not None
        hard_negative = flag == "hard_negative"
        if flag in ("normal", "hard_negative"):
            box = patch.box_to_patch(self._target_box()).float()
            center = self._sample_to_cells(box[:2] + box[2:] / 2).view(1, 2)
            label = gaussian_labels(center, (self.feature_sz, self.feature_sz), self.sigma)
            self.memory.update(test_x, box.to(self.device), label.to(test_x),
                               learning_rate=p.hard_negative_learning_rate if hard_negative else None)
        num_iter = self._due_iterations(hard_negative, p.hard_negative_CG_iter, p.CG_iter)
        if num_iter > 0:
            self.filter_optimizer.run(num_iter)
            self.filter_update_frames.append(self.frame_num)


def create_atom_tracker(net: nn.Module, **params: Any) -> ATOMTracker:
    """The binding's ``tracker_factory``: ``ATOMTracker(net, **params)`` with ATOMTrackerParams fields."""
    return ATOMTracker(net, **params)
