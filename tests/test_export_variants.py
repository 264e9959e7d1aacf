"""ONNX export of the adapter's ablation variants, with side maps of their own (coarser) size."""

from __future__ import annotations

import onnx
import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.export import onnx_session, run_onnx


@pytest.mark.parametrize(
    "options",
    [
        {"side_dims": (24, 40), "fusion": "ffn", "ffn_layers": 3},
        {"side_dims": (24,), "use_query": False, "projection": "none", "d_model": 16, "side_only": True},
    ],
    ids=["ffn-two-sides", "no-query-no-phi-side-only"],
)
def test_variants_export_with_side_maps_of_their_own_size(tmp_path, options) -> None:
    torch.manual_seed(1)
    config = {"main_dim": 16, "d_model": 32, "num_layers": 2, "nhead": 4, "dim_feedforward": 64, "projection_dim": 48}
    adapter = fa.FeatureFusionAdapter(**{**config, **options}).eval()
    side_dims = list(adapter.config.side_dims)
    path = fa.export_onnx(adapter, tmp_path / "adapter.onnx", feature_size=(6, 6), check=False)
    assert [i.name for i in onnx.load(str(path)).graph.input] == ["main"] + [f"side{k}" for k in range(len(side_dims))]
    sizes = [(9, 11)] + [(5 + k, 4 + 2 * k) for k in range(len(side_dims))]  # sides coarser than main
    generator = torch.Generator().manual_seed(3)
    tensors = [torch.randn(2, c, h, w, generator=generator) for c, (h, w) in zip([16, *side_dims], sizes)]
    with torch.no_grad():
        expected = adapter(tensors[0], tensors[1:])
    assert torch.allclose(run_onnx(onnx_session(path), tensors), expected, atol=1e-4, rtol=0)
