"""Layers shared by tracker families, side branches and the adapter."""

from .normalization import InstanceL2Norm, head_feature_scale
from .position_encoding import LinearSinePositionEncoding
from .prroi_pool import PrRoIPool2D
from .resnet import BasicBlock, Bottleneck, ResNet, resnet18, resnet34, resnet50, resnet101

__all__ = [
    "BasicBlock",
    "Bottleneck",
    "InstanceL2Norm",
    "LinearSinePositionEncoding",
    "PrRoIPool2D",
    "ResNet",
    "head_feature_scale",
    "resnet18",
    "resnet34",
    "resnet50",
    "resnet101",
]
