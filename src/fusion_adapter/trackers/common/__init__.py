"""Building blocks shared by the online trackers of several families (DiMP, ATOM).

``optimization``: Gauss-Newton / conjugate-gradient least squares over lists of tensors (ATOM's online classifier).
``augmentation``: the augmented first-frame samples and the feature-dropout copies (DiMP and ATOM).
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
from .optimization import ConjugateGradient, GaussNewtonCG, Preconditioner, ResidualFn, axpy, inner

__all__ = [
    "ATOM_AUGMENTATION",
    "DIMP_AUGMENTATION",
    "AugmentationParams",
    "ConjugateGradient",
    "GaussNewtonCG",
    "Preconditioner",
    "ResidualFn",
    "SampleTransform",
    "augment_initial_patch",
    "axpy",
    "expanded_patch_size",
    "feature_dropout",
    "inner",
]
