"""onnxruntime vs eager PyTorch latency of the default FeatureFusionAdapter on one 18x18 feature map.

Run: ``python benchmarks/export.py [--threads 2] [--repeats 200] [--batch 1]``. It exports the paper's
adapter (main 256, one 256-d side stream, 4 layers, d_model 256, 8 heads, feed-forward 2048) with
``fa.export_onnx``, checks parity, then times both on the CPU with the same thread count.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

import fusion_adapter as fa


def _interleaved_timings(runs: dict, repeats: int, warmup: int) -> dict[str, list[float]]:
    """Milliseconds per call of each function, alternating calls so both see the same machine load."""
    for _ in range(warmup):
        for run in runs.values():
            run()
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            start = time.perf_counter()
            run()
            times[name].append((time.perf_counter() - start) * 1e3)
    return times


def _cpu_name() -> str:
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def _summary(times: list[float]) -> dict[str, float]:
    ordered = sorted(times)
    return {
        "median_ms": round(statistics.median(ordered), 3),
        "p90_ms": round(ordered[int(0.9 * (len(ordered) - 1))], 3),
        "min_ms": round(ordered[0], 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(), help="intra-op threads for both")
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--size", type=int, default=18, help="feature map height and width")
    args = parser.parse_args()

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    adapter = fa.FeatureFusionAdapter(main_dim=256, side_dims=(256,)).eval()
    main_map = torch.randn(args.batch, 256, args.size, args.size)
    side_map = torch.randn(args.batch, 256, args.size, args.size)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "adapter.onnx"
        started = time.perf_counter()
        fa.export_onnx(adapter, path)
        export_s = time.perf_counter() - started
        options = ort.SessionOptions()
        options.intra_op_num_threads = args.threads
        options.inter_op_num_threads = 1
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        feeds = {"main": main_map.numpy(), "side0": side_map.numpy()}
        with torch.no_grad():
            expected = adapter(main_map, [side_map]).numpy()
            times = _interleaved_timings(
                {"torch": lambda: adapter(main_map, [side_map]), "onnxruntime": lambda: session.run(["fused"], feeds)},
                args.repeats,
                args.warmup,
            )
        error = float(np.abs(session.run(["fused"], feeds)[0] - expected).max())
    result = {
        "command": "python benchmarks/export.py " + " ".join(
            f"--{k} {v}" for k, v in (("threads", args.threads), ("repeats", args.repeats), ("batch", args.batch), ("size", args.size))
        ),
        "cpu": f"{_cpu_name()} ({os.cpu_count()} logical cores)",
        "threads": args.threads,
        "input": f"main ({args.batch},256,{args.size},{args.size}) + side0 ({args.batch},256,{args.size},{args.size})",
        "parameters_M": round(sum(p.numel() for p in adapter.parameters()) / 1e6, 3),
        "torch": {"version": torch.__version__, **_summary(times["torch"])},
        "onnxruntime": {"version": ort.__version__, **_summary(times["onnxruntime"])},
        "max_abs_difference": error,
        "export_seconds": round(export_s, 1),
    }
    for stat in ("median", "min"):
        result[f"onnxruntime_speedup_{stat}"] = round(
            result["torch"][f"{stat}_ms"] / result["onnxruntime"][f"{stat}_ms"], 2
        )
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
