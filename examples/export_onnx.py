"""Export a fusion adapter to ONNX and run it with onnxruntime, next to PyTorch.

Exports a trained adapter (a directory written by ``fa.save_adapter`` or by training, e.g.
``runs/tomp_tiny-synthetic/adapter``) or, without one, a freshly built adapter of the size the
``tomp_tiny`` recipe trains. The file takes the tracker's head features ``main`` and the side maps
``side0, side1, ...`` (batch and spatial sizes dynamic) and returns the fused features into ``--out`` (default
``runs/export-example``). Run:

    python examples/export_onnx.py
    python examples/export_onnx.py --adapter runs/tomp_tiny-synthetic/adapter --out runs/export-trained
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime
import torch

import fusion_adapter as fa
from fusion_adapter.export import export_onnx
from fusion_adapter.side import side_dims


@dataclass(frozen=True)
class ExportReport:
    """The exported file and how far onnxruntime is from PyTorch on fresh inputs."""

    onnx_path: Path
    max_abs_difference: float


OUT = Path("runs/export-example")


def fresh_adapter() -> fa.FeatureFusionAdapter:
    """An untrained adapter for tomp_tiny + trans2seg_tiny, sized from the binding and the side branch, with the
    settings of the bundled recipe tomp_tiny-synthetic (its [adapter] table)."""
    side = fa.side_branches.create("trans2seg_tiny")
    main_dim = fa.trackers.get("tomp_tiny").feature_dim
    return fa.FeatureFusionAdapter(
        main_dim=main_dim, side_dims=side_dims(side), d_model=64, num_layers=2, nhead=4, dim_feedforward=256,
        projection_dim=256,
    )  # fmt: skip


def main(
    out_dir: Path = OUT,
    adapter_dir: Path | None = None,
    feature_size: tuple[int, int] = (10, 10),
) -> ExportReport:
    """Export, then run the ONNX file in onnxruntime on inputs of another size and compare with PyTorch."""
    adapter = fa.load_adapter(adapter_dir)[0] if adapter_dir is not None else fresh_adapter()
    adapter.eval()
    onnx_path = export_onnx(adapter, out_dir / "adapter.onnx", feature_size=feature_size)

    config = adapter.config
    height, width = feature_size
    generator = torch.Generator().manual_seed(0)
    main_features = torch.randn(3, config.main_dim, height + 2, width + 2, generator=generator)
    side_maps = [torch.randn(3, channels, height + 2, width + 2, generator=generator) for channels in config.side_dims]

    session = onnxruntime.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    feeds = {"main": main_features.numpy()} | {f"side{k}": side.numpy() for k, side in enumerate(side_maps)}
    (onnx_output,) = session.run(["fused"], feeds)
    with torch.no_grad():
        torch_output = adapter(main_features, side_maps).numpy()

    report = ExportReport(onnx_path, float(np.abs(onnx_output - torch_output).max()))
    inputs = ", ".join(f"{i.name} {i.shape}" for i in session.get_inputs())
    print(f"wrote {onnx_path} ({onnx_path.stat().st_size / 1e6:.1f} MB): inputs {inputs}")
    print(f"onnxruntime vs PyTorch on {tuple(onnx_output.shape)}: max |difference| {report.max_abs_difference:.2e}")
    return report


def adapter_directory(text: str) -> Path:
    """argparse type: a directory holding adapter.json (from fa.save_adapter or training)."""
    path = Path(text)
    if not (path / "adapter.json").is_file():
        raise argparse.ArgumentTypeError(f"{text!r} holds no adapter.json; pass a directory written by fa.save_adapter")
    return path


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options of the example."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT, help=f"folder for adapter.onnx (default: {OUT})")
    parser.add_argument("--adapter", type=adapter_directory, help="trained adapter directory (default: a fresh one)")
    parser.add_argument("--feature-size", type=int, nargs=2, default=(10, 10), metavar=("H", "W"),
                        help="feature-map size to trace with (tomp_tiny: 10 10, tomp50: 18 18)")
    args = parser.parse_args(argv)
    if min(args.feature_size) < 1:
        parser.error("--feature-size must be positive")
    return args


if __name__ == "__main__":
    arguments = parse_args()
    main(arguments.out, arguments.adapter, tuple(arguments.feature_size))
