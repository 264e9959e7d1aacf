"""``fusion-adapter export ADAPTER_DIR --out adapter.onnx``: an adapter directory to an ONNX file."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import precision as precisions
from . import threads


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    parser.add_argument("adapter_dir", type=Path, help="directory holding adapter.json and adapter.safetensors")
    parser.add_argument("--out", type=Path, default=None, help="ONNX file to write (default: ADAPTER_DIR/adapter.onnx)")
    parser.add_argument(
        "--feature-size", type=int, nargs=2, default=(18, 18), metavar=("H", "W"),
        help="feature-map size of the example inputs the graph is traced with (sizes stay dynamic)",
    )
    parser.add_argument("--opset", type=int, default=None, help="ONNX opset (default: the exporter's)")
    parser.add_argument(
        "--atol", type=float, default=None,
        help="largest onnxruntime-vs-PyTorch difference accepted (default 1e-4 for fp32, 2e-3 for fp16)",
    )  # fmt: skip
    precisions.add_arguments(
        parser, "the file's weights (inputs and output stay float32)", "fp32", default="fp32",
        auto_help="fp32; bf16 is refused, onnxruntime's CPU provider has no bfloat16 kernels", autocast_tracker=False,
    )  # fmt: skip
    parser.add_argument("--no-check", action="store_true", help="skip the onnxruntime parity check")
    threads.add_argument(parser)


def check_output(out: Path, adapter_dir: Path) -> None:
    """Refuse an output that is not an ``.onnx`` file or that would replace a file of the adapter folder itself."""
    from .checkpoint import CONFIG_FILE, FINETUNED_FILE, WEIGHTS_FILE
    from .errors import FusionAdapterError

    inputs = {(Path(adapter_dir) / name).resolve() for name in (CONFIG_FILE, WEIGHTS_FILE, FINETUNED_FILE)}
    if out.resolve() in inputs:
        raise FusionAdapterError(
            f"--out {out} is a file of the adapter being exported; writing it would destroy the adapter: give another "
            "name, e.g. --out adapter.onnx"
        )
    if out.suffix != ".onnx":
        raise FusionAdapterError(f"--out {out} must name an .onnx file (e.g. {out.with_suffix('.onnx').name})")


def run(args: argparse.Namespace) -> int:
    """Run the command; returns the exit status."""
    from .checkpoint import load_adapter
    from .export import PRECISION_ATOL, export_onnx, export_precision

    precision = export_precision(args.precision)  # a refusal comes before anything is loaded
    threads.apply(args)
    atol = PRECISION_ATOL[precision] if args.atol is None else args.atol
    out = args.out if args.out is not None else Path(args.adapter_dir) / "adapter.onnx"
    check_output(out, args.adapter_dir)
    adapter, info = load_adapter(args.adapter_dir)
    if info.finetuned is not None:
        print(f"note: the run also trained {', '.join(info.finetuned.modules)} of the tracker end to end; the ONNX "
              "file holds the adapter alone (fa.export.FusedFeaturePath exports the whole fused feature path)")
    export_onnx(
        adapter,
        out,
        feature_size=tuple(args.feature_size),
        opset=args.opset,
        check=not args.no_check,
        atol=atol,
        precision=precision,
    )
    cfg = adapter.config
    sides = ", ".join(f"side{k} (B,{c},h{k},w{k})" for k, c in enumerate(cfg.side_dims))
    checked = "" if args.no_check else f"; matches PyTorch within {atol:g} in onnxruntime"
    print(f"wrote {out} ({precision}): inputs main (B,{cfg.main_dim},h,w), {sides} -> fused "
          f"(B,{cfg.main_dim},h,w){checked}")
    return 0
