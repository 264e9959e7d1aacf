"""`fusion-adapter export ADAPTER_DIR --out adapter.onnx`."""

from __future__ import annotations

import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.cli import main
from fusion_adapter.export import onnx_session, run_onnx


def test_export_cli_writes_a_checked_onnx_file(tmp_path, capsys) -> None:
    torch.manual_seed(2)
    adapter = fa.FeatureFusionAdapter(16, (8,), d_model=32, num_layers=2, nhead=4, dim_feedforward=64)
    fa.save_adapter(tmp_path / "adapter", adapter)
    out = tmp_path / "adapter.onnx"
    assert main(["export", str(tmp_path / "adapter"), "--out", str(out), "--feature-size", "6", "6"]) == 0
    assert "matches PyTorch within 0.0001" in capsys.readouterr().out
    main_map, side = torch.randn(2, 16, 5, 7), torch.randn(2, 8, 5, 7)
    with torch.no_grad():
        expected = adapter.eval()(main_map, [side])
    assert torch.allclose(run_onnx(onnx_session(out), [main_map, side]), expected, atol=1e-4, rtol=0)


def test_export_cli_names_a_missing_directory(tmp_path, capsys) -> None:
    assert main(["export", str(tmp_path / "nowhere"), "--out", str(tmp_path / "a.onnx")]) == 1
    captured = capsys.readouterr()
    assert captured.err.startswith("error: ") and "adapter.json" in captured.err and "Traceback" not in captured.err
    with pytest.raises(FileNotFoundError, match="adapter.json"):
        main(["export", str(tmp_path / "nowhere"), "--out", str(tmp_path / "a.onnx"), "--debug"])


@pytest.mark.parametrize("name", ["adapter.safetensors", "adapter.json", "adapter.txt"])
def test_export_never_writes_over_the_adapter_it_exports(tmp_path, capsys, name) -> None:
    """Regression: `export A --out A/adapter.safetensors` printed "wrote ..." and A no longer loaded."""
    torch.manual_seed(2)
    fa.save_adapter(tmp_path / "adapter", fa.FeatureFusionAdapter(16, (8,), d_model=32, num_layers=1, nhead=4))
    before = {p.name: p.read_bytes() for p in (tmp_path / "adapter").iterdir()}
    assert main(["export", str(tmp_path / "adapter"), "--out", str(tmp_path / "adapter" / name)]) == 1
    err = capsys.readouterr().err
    assert "would destroy the adapter" in err if name != "adapter.txt" else "must name an .onnx file" in err
    assert {p.name: p.read_bytes() for p in (tmp_path / "adapter").iterdir()} == before
    fa.load_adapter(tmp_path / "adapter")
