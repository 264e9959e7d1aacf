"""examples/custom_side_branch.py: a parameter-free kornia branch runs and feeds an adapter."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch

import fusion_adapter as fa

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "custom_side_branch.py"


def test_edge_cue_example_runs_and_registers() -> None:
    spec = importlib.util.spec_from_file_location("custom_side_branch_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    try:
        fused = module.main()
        assert fused.shape == (2, 256, 18, 18) and torch.isfinite(fused).all()
        side = fa.side_branches.create("edge_cue", stride=8)
        assert [(i.channels, i.stride) for i in side.feature_info] == [(2, 8)]
        assert len(list(side.parameters())) == 0 and not side.training
        flat = torch.zeros(1, 3, 64, 64)            # a uniform image has no edges
        assert side(flat).abs().max() < 2e-3        # (kornia's Sobel magnitude adds sqrt(1e-6))
        step = flat.clone()
        step[..., 32:] = 1.0                       # a vertical edge lights up its cells only
        cue = side(step)
        assert cue.shape == (1, 2, 8, 8) and cue[0, 0, :, 3:5].min() > 5e-3 and cue[0, 0, :, :3].max() < 2e-3
    finally:
        fa.side_branches.unregister("edge_cue")
