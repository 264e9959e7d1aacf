"""Building blocks shared by the online trackers of several families (ToMP, DiMP, ATOM).

``frames``: frame conversion (HxWx3 uint8 RGB; grayscale / RGBA converted) and box checks.
``patches``: search-region sampling with pytracking's 'replicate' / 'inside_major' border modes (kornia).
``localization``: score-map localisation with the not-found / distractor / hard-negative flags.
``memory``: a bounded sample memory with learning-rate weights (DiMP, ATOM).
``iou_refine``: IoU-Net box refinement by gradient ascent on the predicted IoU (DiMP, ATOM).
``optimization``: Gauss-Newton / conjugate-gradient least squares over lists of tensors (ATOM's online classifier).
``augmentation``: the augmented first-frame samples and the feature-dropout copies (DiMP and ATOM).
``proposals``: IoU-Net training proposals, box IoU and batch-seeded sampling (DiMP and ATOM objectives).
``params``: the tracker settings DiMP and ATOM share (sampling, memory, localisation, IoU-Net).
``online``: ``OnlineTracker``, the skeleton of DiMP's and ATOM's trackers (start, initial samples, search
patches, localisation, IoU-Net refinement, target state); each family adds its classifier.
"""

from __future__ import annotations

from .augmentation import (
    ATOM_AUGMENTATION,
    DIMP_AUGMENTATION,
    AugmentationParams,
    SampleTransform,
    augment_initial_patch,
    expanded_patch_size,
    feature_dropout,
)
from .frames import check_box, check_frame, check_frame_size, frame_to_tensor
from .iou_refine import (
    BoxRefinementParams,
    IoUPredictor,
    RefinedBox,
    initial_proposals,
    iounet_modulation,
    iounet_predictor,
    optimize_boxes,
    refine_box,
    select_box,
)
from .localization import FLAGS, Localization, LocalizationParams, localize, peak
from .memory import SampleMemory
from .optimization import ConjugateGradient, GaussNewtonCG, Preconditioner, ResidualFn, axpy, inner
from .params import OnlineTrackerParams
from .patches import BORDER_MODES, Patch, place_patch, sample_patch
from .proposals import (
    PROPOSAL_MIN_IOU,
    PROPOSAL_SIGMA_FACTORS,
    batch_seed,
    best_proposal_iou,
    box_iou,
    sample_proposals,
)

__all__ = [
    "ATOM_AUGMENTATION",
    "BORDER_MODES",
    "DIMP_AUGMENTATION",
    "FLAGS",
    "PROPOSAL_MIN_IOU",
    "PROPOSAL_SIGMA_FACTORS",
    "AugmentationParams",
    "BoxRefinementParams",
    "ConjugateGradient",
    "GaussNewtonCG",
    "IoUPredictor",
    "Localization",
    "OnlineTrackerParams",
    "LocalizationParams",
    "Patch",
    "Preconditioner",
    "RefinedBox",
    "ResidualFn",
    "SampleMemory",
    "SampleTransform",
    "augment_initial_patch",
    "axpy",
    "batch_seed",
    "best_proposal_iou",
    "box_iou",
    "check_box",
    "check_frame",
    "check_frame_size",
    "expanded_patch_size",
    "feature_dropout",
    "frame_to_tensor",
    "initial_proposals",
    "inner",
    "iounet_modulation",
    "iounet_predictor",
    "localize",
    "optimize_boxes",
    "peak",
    "place_patch",
    "refine_box",
    "sample_patch",
    "sample_proposals",
    "select_box",
]
