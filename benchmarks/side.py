"""Per-frame cost of the side branches at each precision, as a fused tracker runs them.

For each branch (default ``trans2seg_tiny`` and ``trans2seg``, random weights unless bundled) it times one
ToMP-50 search crop (1x3x288x288, the tracker's normalisation) in fp32, in bf16 under plain autocast
(every weight cast on every call), and in bf16 as ``fa.attach(..., precision="bf16")`` runs side branches
(autocast, the frozen linear and convolution weights cast once, convolutions channels-last), the
variants alternating call by call (medians), and prints the cosine similarity of that path's features
to the fp32 ones (per map, the smallest over a few random crops).

    .venv/bin/python benchmarks/side.py [--threads N] [--repeats 15] [--branches trans2seg_tiny trans2seg]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
import torch.nn.functional as F

import fusion_adapter as fa
from fusion_adapter.precision import LowPrecisionWeights


def bf16(module: torch.nn.Module, crop: torch.Tensor, weights: LowPrecisionWeights | None = None) -> torch.Tensor:
    """The branch under CPU autocast; with ``weights``, those cast weights in place (as a fused model runs it)."""
    with torch.autocast("cpu", dtype=torch.bfloat16):
        if weights is None:
            return module(crop)
        with weights.installed():
            return module(crop)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--size", type=int, default=288, help="crop side in pixels (ToMP-50: 288)")
    parser.add_argument("--branches", nargs="+", default=["trans2seg_tiny", "trans2seg"])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, 1x3x{args.size}x{args.size}, medians of "
          f"{args.repeats}, load {os.getloadavg()[0]:.2f}")  # fmt: skip
    print("| branch | params | fp32 ms | bf16 autocast ms | bf16 as fa.attach runs it ms | speed-up | cosine to fp32 |")
    print("|---|---|---|---|---|---|---|")
    for name in args.branches:
        torch.manual_seed(0)
        branch = fa.side_branches.create(name).eval()
        weights = LowPrecisionWeights(branch, torch.bfloat16, frozen_only=True, channels_last=True)
        crops = torch.randn(4, 1, 3, args.size, args.size)
        with torch.inference_mode():
            cosine = 1.0
            for crop in crops:
                low = bf16(branch, crop, weights)
                cosine = min(cosine, float(F.cosine_similarity(low.float().flatten(1), branch(crop).flatten(1))))
            crop = crops[0]
            variants = {"fp32": lambda b=branch, c=crop: b(c), "bf16": lambda b=branch, c=crop: bf16(b, c),
                        "attach": lambda b=branch, c=crop, w=weights: bf16(b, c, w)}  # fmt: skip
            for fn in variants.values():
                fn()
            times: dict[str, list[float]] = {k: [] for k in variants}
            for _ in range(args.repeats):
                for key, fn in variants.items():
                    start = time.perf_counter()
                    fn()
                    times[key].append(time.perf_counter() - start)
        ms = {k: statistics.median(v) * 1e3 for k, v in times.items()}
        params = sum(p.numel() for p in branch.parameters()) / 1e6
        print(f"| {name} | {params:.1f} M | {ms['fp32']:.1f} | {ms['bf16']:.1f} | {ms['attach']:.1f} | "
              f"{ms['fp32'] / ms['attach']:.2f}x | {cosine:.5f} |")  # fmt: skip
    print(f"load after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
