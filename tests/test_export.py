"""ONNX export of adapters: names, dynamic axes, onnxruntime parity with PyTorch to 1e-4."""

from __future__ import annotations

import onnx
import pytest
import torch
from torch import nn

import fusion_adapter as fa
from fusion_adapter.export import FusedFeaturePath, export_fused_path_onnx, onnx_session, run_onnx


def _dims(value_info) -> list:
    return [d.dim_param or d.dim_value for d in value_info.type.tensor_type.shape.dim]


def _inputs(batch: int, dims: list[int], sizes: list[tuple[int, int]], seed: int) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return [torch.randn(batch, c, h, w, generator=generator) for c, (h, w) in zip(dims, sizes)]


def test_default_adapter_exports_and_matches_pytorch(tmp_path) -> None:
    torch.manual_seed(0)
    adapter = fa.FeatureFusionAdapter(main_dim=256, side_dims=(256,)).eval()
    path = fa.export_onnx(adapter, tmp_path / "adapter.onnx", check=False)
    model = onnx.load(str(path))
    assert [i.name for i in model.graph.input] == ["main", "side0"]
    assert [o.name for o in model.graph.output] == ["fused"]
    main_dims, side_dims, out_dims = _dims(model.graph.input[0]), _dims(model.graph.input[1]), _dims(model.graph.output[0])
    assert main_dims[1] == 256 and all(isinstance(d, str) for d in main_dims[::2] + main_dims[3:])
    assert all(isinstance(d, str) for d in (side_dims[0], side_dims[2], side_dims[3], out_dims[0], out_dims[2], out_dims[3]))
    assert not list(tmp_path.glob("*.data"))  # weights inside the one file
    session = onnx_session(path)
    for batch, size in ((1, (18, 18)), (3, (7, 12))):
        main, side = _inputs(batch, [256, 256], [size, size], seed=batch)
        with torch.no_grad():
            expected = adapter(main, [side])
        actual = run_onnx(session, [main, side])
        assert actual.shape == expected.shape
        assert torch.allclose(actual, expected, atol=1e-4, rtol=0)


def test_export_refuses_non_adapters(tmp_path) -> None:
    with pytest.raises(TypeError, match="exports a fa.FeatureFusionAdapter"):
        fa.export_onnx(torch.nn.Linear(2, 2), tmp_path / "x.onnx")


def test_fused_path_with_side_maps_as_inputs(tmp_path) -> None:
    torch.manual_seed(1)
    net = nn.Sequential(nn.Conv2d(3, 16, 16, stride=16)).eval()
    adapter = fa.FeatureFusionAdapter(16, (5,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64).eval()
    path_module = FusedFeaturePath(net, adapter, fa.HookSpec("0", "0"))
    assert path_module.num_side_inputs == 1
    with pytest.raises(ValueError, match="side_shapes"):
        export_fused_path_onnx(path_module, tmp_path / "x.onnx", image_size=(64, 64))
    out = export_fused_path_onnx(path_module, tmp_path / "fused.onnx", image_size=(64, 64), side_shapes=[(5, 2, 2)])
    assert [i.name for i in onnx.load(str(out)).graph.input] == ["images", "side0"]
    images, depth = torch.randn(1, 3, 64, 64), torch.randn(1, 5, 2, 2)
    with torch.no_grad():
        expected = adapter(net(images), [depth])
    assert torch.allclose(run_onnx(onnx_session(out), [images, depth]), expected, atol=1e-4, rtol=0)
