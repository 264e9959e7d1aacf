"""Layers shared by tracker families, side branches and the adapter."""

from .normalization import InstanceL2Norm, head_feature_scale

__all__ = ["InstanceL2Norm", "head_feature_scale"]
