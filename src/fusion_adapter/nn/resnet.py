"""ResNet backbones with torchvision's state-dict key names, returning a dict of requested layers.

pytracking trackers and Trans2Seg-style side branches both use ResNets; keeping torchvision's key
layout (``conv1``, ``bn1``, ``layer1..4`` of ``BasicBlock``/``Bottleneck`` blocks with
``conv1/bn1/conv2/bn2[/conv3/bn3]`` and ``downsample.0/1``, ``fc``) lets their checkpoints load with
``strict=True``.

API (stable)::

    net = resnet50(output_layers=("layer2", "layer3"))      # also resnet18 / resnet34 / resnet101
    feats = net(images)                                      # {"layer2": (B,512,H/8,W/8), "layer3": (B,1024,H/16,W/16)}
    feats = net(images, output_layers=["layer3"])           # per-call override
    net.out_channels("layer3"), net.out_stride("layer3")    # 1024, 16 (FeatureInfo-style metadata)

Layer names: ``"conv1"`` (stem after bn1 + ReLU, stride 2), ``"layer1"`` .. ``"layer4"``
(strides 4, 8, 16, 32 unless dilated) and ``"fc"`` (logits; needs ``num_classes``). Computation stops after
the deepest requested layer. Options on every constructor (all keyword-only):

- ``deep_stem=True``: the 7x7 stem conv becomes three 3x3 convs (ResNet-"c", as in Trans2Seg's
  ResNet-50c): ``conv1`` is an ``nn.Sequential``
  ``[conv3x3(3, s, stride 2), BN(s), ReLU, conv3x3(s, s), BN(s), ReLU, conv3x3(s, 2s)]`` with
  ``s = stem_width`` (default 64, so 64-64-128), followed by ``bn1`` over ``2s`` channels. Keys:
  ``conv1.0/.1/.3/.4/.6`` and ``bn1``.
- ``output_stride=16``: layer4 keeps stride 16 by using stride 1 and dilation 2 (the first block of
  layer4 keeps dilation 1 in its 3x3 conv, the others use 2, as torchvision does). ``8`` also dilates
  layer3. Default 32.
- ``base_width`` (default 64) scales every stage: planes are ``base_width * (1, 2, 4, 8)`` and the
  plain stem has ``base_width`` channels; ``layers=(n1, n2, n3, n4)`` overrides the block counts. Use
  e.g. ``resnet18(base_width=16, layers=(1, 1, 1, 1))`` for tiny test models.
- ``num_classes`` (default 1000 like torchvision/pytracking so their checkpoints load; ``None`` drops
  ``avgpool``/``fc``) and ``norm_layer`` (default ``nn.BatchNorm2d``; called with the channel count).
- ``in_channels`` (default 3): channels of the input images, e.g. 1 for a depth or thermal ResNet; only
  the first conv's input changes.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence

import torch
from torch import nn

from ..errors import FusionAdapterError, UnknownNameError

NormLayer = Callable[[int], nn.Module]

LAYER_NAMES = ("conv1", "layer1", "layer2", "layer3", "layer4", "fc")


def _conv3x3(in_planes: int, out_planes: int, stride: int = 1, dilation: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_planes, out_planes, 3, stride=stride, padding=dilation, dilation=dilation, bias=False)


def _conv1x1(in_planes: int, out_planes: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_planes, out_planes, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual connection (ResNet-18/34)."""

    expansion = 1

    def __init__(
        self,
        inplanes: int,
        planes: int,
        stride: int = 1,
        downsample: nn.Module | None = None,
        dilation: int = 1,
        norm_layer: NormLayer = nn.BatchNorm2d,
    ) -> None:
        super().__init__()
        self.conv1 = _conv3x3(inplanes, planes, stride, dilation)
        self.bn1 = norm_layer(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes, 1, dilation)
        self.bn2 = norm_layer(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (strided, dilated) -> 1x1 with 4x expansion (ResNet-50/101, torchvision v1.5)."""

    expansion = 4

    def __init__(
        self,
        inplanes: int,
        planes: int,
        stride: int = 1,
        downsample: nn.Module | None = None,
        dilation: int = 1,
        norm_layer: NormLayer = nn.BatchNorm2d,
    ) -> None:
        super().__init__()
        self.conv1 = _conv1x1(inplanes, planes)
        self.bn1 = norm_layer(planes)
        self.conv2 = _conv3x3(planes, planes, stride, dilation)
        self.bn2 = norm_layer(planes)
        self.conv3 = _conv1x1(planes, planes * self.expansion)
        self.bn3 = norm_layer(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """A ResNet whose forward returns an ordered dict of the requested layers' outputs."""

    def __init__(
        self,
        block: type[BasicBlock] | type[Bottleneck],
        layers: Sequence[int],
        *,
        output_layers: Iterable[str] = ("layer3",),
        base_width: int = 64,
        deep_stem: bool = False,
        stem_width: int = 64,
        output_stride: int = 32,
        num_classes: int | None = 1000,
        norm_layer: NormLayer = nn.BatchNorm2d,
        in_channels: int = 3,
    ) -> None:
        super().__init__()
        if not isinstance(in_channels, int) or in_channels < 1:
            raise FusionAdapterError(f"in_channels must be a positive int, got {in_channels!r}")
        if len(layers) != 4 or any(int(n) < 1 for n in layers):
            raise FusionAdapterError(f"layers must be four positive block counts, got {tuple(layers)!r}")
        if output_stride not in (8, 16, 32):
            raise FusionAdapterError(f"output_stride must be 8, 16 or 32, got {output_stride!r}")
        if base_width < 1 or stem_width < 1:
            raise FusionAdapterError("base_width and stem_width must be positive")
        self.num_classes = num_classes
        self.output_layers = self._check_layers(output_layers, num_classes)
        self.block_counts = tuple(int(n) for n in layers)
        self.deep_stem = deep_stem
        self.output_stride = output_stride
        self.in_channels = in_channels

        if deep_stem:
            self.inplanes = 2 * stem_width
            self.conv1 = nn.Sequential(
                _conv3x3(in_channels, stem_width, stride=2),
                norm_layer(stem_width),
                nn.ReLU(inplace=True),
                _conv3x3(stem_width, stem_width),
                norm_layer(stem_width),
                nn.ReLU(inplace=True),
                _conv3x3(stem_width, 2 * stem_width),
            )
        else:
            self.inplanes = base_width
            self.conv1 = nn.Conv2d(in_channels, base_width, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = norm_layer(self.inplanes)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)

        self._dilation = 1
        self._stride = 4
        self._channels = {"conv1": self.inplanes}
        self._strides = {"conv1": 2}
        dilate = {"layer3": output_stride == 8, "layer4": output_stride in (8, 16)}
        for index, (name, count) in enumerate(zip(("layer1", "layer2", "layer3", "layer4"), self.block_counts)):
            planes = base_width * 2**index
            stride = 1 if index == 0 else 2
            setattr(self, name, self._make_layer(block, planes, count, stride, dilate.get(name, False), norm_layer))
            self._channels[name] = planes * block.expansion
            self._strides[name] = self._stride

        if num_classes is not None:
            self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
            self.fc = nn.Linear(self.inplanes, num_classes)
            self._channels["fc"] = num_classes
        self._init_weights()

    @staticmethod
    def _check_layers(output_layers: Iterable[str], num_classes: int | None) -> tuple[str, ...]:
        names = (output_layers,) if isinstance(output_layers, str) else tuple(output_layers)
        if not names:
            raise FusionAdapterError(f"output_layers is empty; choose from {LAYER_NAMES}")
        for name in names:
            if name not in LAYER_NAMES:
                raise FusionAdapterError(f"unknown ResNet output layer {name!r}; choose from {LAYER_NAMES}")
            if name == "fc" and num_classes is None:
                raise FusionAdapterError("output layer 'fc' needs num_classes (this ResNet was built without fc)")
        return names

    def _make_layer(
        self,
        block: type[BasicBlock] | type[Bottleneck],
        planes: int,
        blocks: int,
        stride: int,
        dilate: bool,
        norm_layer: NormLayer,
    ) -> nn.Sequential:
        previous_dilation = self._dilation
        if dilate:
            self._dilation *= stride
            stride = 1
        self._stride *= stride
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                _conv1x1(self.inplanes, planes * block.expansion, stride), norm_layer(planes * block.expansion)
            )
        modules = [block(self.inplanes, planes, stride, downsample, previous_dilation, norm_layer)]
        self.inplanes = planes * block.expansion
        modules += [block(self.inplanes, planes, 1, None, self._dilation, norm_layer) for _ in range(1, blocks)]
        return nn.Sequential(*modules)

    def _init_weights(self) -> None:
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, (nn.BatchNorm2d, nn.GroupNorm)):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def out_channels(self, layer: str) -> int:
        """Channels of a named output layer (e.g. 1024 for ResNet-50 'layer3')."""
        if layer not in self._channels:
            raise UnknownNameError(f"unknown layer {layer!r}; this ResNet has {tuple(self._channels)}")
        return self._channels[layer]

    def out_stride(self, layer: str) -> int:
        """Stride of a named output layer with respect to the input image."""
        if layer not in self._strides:
            raise UnknownNameError(f"layer {layer!r} has no spatial stride; choose from {tuple(self._strides)}")
        return self._strides[layer]

    def forward(self, x: torch.Tensor, output_layers: Iterable[str] | None = None) -> OrderedDict[str, torch.Tensor]:
        """Run the network up to the deepest requested layer; return ``{name: tensor}`` in request order."""
        names = self.output_layers if output_layers is None else self._check_layers(output_layers, self.num_classes)
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise FusionAdapterError(
                f"ResNet expects images of shape (B, {self.in_channels}, H, W), got {tuple(x.shape)}"
            )
        wanted = set(names)
        last = max(LAYER_NAMES.index(n) for n in names)
        found: dict[str, torch.Tensor] = {}
        x = self.relu(self.bn1(self.conv1(x)))
        found["conv1"] = x
        if last > 0:
            x = self.maxpool(x)
            for name in ("layer1", "layer2", "layer3", "layer4")[:last]:
                x = getattr(self, name)(x)
                if name in wanted:
                    found[name] = x
            if last == LAYER_NAMES.index("fc"):
                found["fc"] = self.fc(torch.flatten(self.avgpool(x), 1))
        return OrderedDict((n, found[n]) for n in names)


def _build(block: type[BasicBlock] | type[Bottleneck], default_layers: Sequence[int], layers: Sequence[int] | None, **kwargs) -> ResNet:
    return ResNet(block, default_layers if layers is None else layers, **kwargs)


def resnet18(*, layers: Sequence[int] | None = None, **kwargs) -> ResNet:
    """ResNet-18 (BasicBlock, 2-2-2-2); keyword options as documented in the module docstring."""
    return _build(BasicBlock, (2, 2, 2, 2), layers, **kwargs)


def resnet34(*, layers: Sequence[int] | None = None, **kwargs) -> ResNet:
    """ResNet-34 (BasicBlock, 3-4-6-3)."""
    return _build(BasicBlock, (3, 4, 6, 3), layers, **kwargs)


def resnet50(*, layers: Sequence[int] | None = None, **kwargs) -> ResNet:
    """ResNet-50 (Bottleneck, 3-4-6-3); ``deep_stem=True, output_stride=16`` gives ResNet-50c/OS16."""
    return _build(Bottleneck, (3, 4, 6, 3), layers, **kwargs)


def resnet101(*, layers: Sequence[int] | None = None, **kwargs) -> ResNet:
    """ResNet-101 (Bottleneck, 3-4-23-3)."""
    return _build(Bottleneck, (3, 4, 23, 3), layers, **kwargs)
