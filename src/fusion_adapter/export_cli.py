"""``fusion-adapter export ADAPTER_DIR --out adapter.onnx``: an adapter directory to an ONNX file."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    parser.add_argument("adapter_dir", type=Path, help="directory holding adapter.json and adapter.safetensors")
    parser.add_argument("--out", type=Path, default=None, help="ONNX file to write (default: ADAPTER_DIR/adapter.onnx)")
    parser.add_argument(
        "--feature-size", type=int, nargs=2, default=(18, 18), metavar=("H", "W"),
        help="feature-map size of the example inputs the graph is traced with (sizes stay dynamic)",
    )
    parser.add_argument("--opset", type=int, default=None, help="ONNX opset (default: the exporter's)")
    parser.add_argument("--atol", type=float, default=1e-4, help="largest onnxruntime-vs-PyTorch difference accepted")
    parser.add_argument("--no-check", action="store_true", help="skip the onnxruntime parity check")


def run(args: argparse.Namespace) -> int:
    """Run the command; returns the exit status."""
    from .checkpoint import load_adapter
    from .export import export_onnx

    adapter, info = load_adapter(args.adapter_dir)
    out = args.out if args.out is not None else Path(args.adapter_dir) / "adapter.onnx"
    export_onnx(
        adapter,
        out,
        feature_size=tuple(args.feature_size),
        opset=args.opset,
        check=not args.no_check,
        atol=args.atol,
    )
    cfg = adapter.config
    sides = ", ".join(f"side{k} (B,{c},h{k},w{k})" for k, c in enumerate(cfg.side_dims))
    checked = "" if args.no_check else f"; matches PyTorch within {args.atol:g} in onnxruntime"
    print(f"wrote {out}: inputs main (B,{cfg.main_dim},h,w), {sides} -> fused (B,{cfg.main_dim},h,w){checked}")
    return 0
