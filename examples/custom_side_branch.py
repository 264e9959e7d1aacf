"""A hand-made, parameter-free side branch in a few lines: edge energy as a crude camouflage cue.

Transparent and camouflaged targets show up in image gradients more than in colour. This branch turns
the tracker's images into two maps at the tracker's feature stride, Sobel gradient magnitude and
Laplacian energy of the grey image, and registers itself so ``fa.side_branches.create("edge_cue")``
builds it. Run: ``python examples/custom_side_branch.py`` (it writes nothing).
"""

from __future__ import annotations

import argparse

import kornia
import torch
import torch.nn.functional as F

import fusion_adapter as fa
from fusion_adapter.side import FeatureInfo, SideBranch, side_dims


@fa.register_side_branch("edge_cue")
class EdgeCue(SideBranch):
    """Sobel magnitude and |Laplacian| of the grey image, averaged over stride x stride cells."""

    def __init__(self, stride: int = 16) -> None:
        # mean 0 / std 1: the branch works on plain [0, 1] RGB, the base class undoes the tracker's norm.
        super().__init__([FeatureInfo(channels=2, stride=stride)], mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0))
        self.stride = stride
        self.freeze()

    def forward_features(self, rgb: torch.Tensor) -> torch.Tensor:
        grey = kornia.color.rgb_to_grayscale(rgb)
        edges = torch.cat([kornia.filters.sobel(grey), kornia.filters.laplacian(grey, 3).abs()], dim=1)
        return F.avg_pool2d(edges, self.stride)


def main() -> torch.Tensor:
    side = fa.side_branches.create("edge_cue")
    adapter = fa.FeatureFusionAdapter(main_dim=256, side_dims=side_dims(side), num_layers=1).eval()
    images = torch.randn(2, 3, 288, 288)        # tracker crops, ImageNet-normalised
    main_features = torch.randn(2, 256, 18, 18)  # what the tracker's head feature module returns
    with torch.no_grad():
        fused = adapter(main_features, [side(images)])
    print(f"edge_cue: {side.feature_info} -> fused features {tuple(fused.shape)}")
    return fused


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options of the example: none but ``--help``."""
    return argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args(argv)


if __name__ == "__main__":
    parse_args()
    main()
