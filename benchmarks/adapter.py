"""Forward cost of the default FeatureFusionAdapter on ToMP-50 maps (18x18x256 main + one side map), fp32 and bf16.

For each precision and batch (1: a single frame; 3: a ToMP-50 step, its 3 frames of 18x18) it prints
milliseconds per frame, the FLOPs the module must do, the rate reached and that rate as a share of a
square matrix multiply of the same FLOPs in the same precision, timed in the same run (the practical
roofline), and bf16's speed-up over fp32. bf16 runs as ``fa.attach(..., precision="bf16")`` runs it in
a tracker: float32 main features from the tracker, bf16 side features from the side cache, the adapter's
weights cast once (``LowPrecisionWeights``), float32 output. Variants alternate call by call, so load
from other processes hits them alike; medians. ``--straightforward`` adds the fp32 comparison with the
stock encoder (issue 2); ``--profile`` prints the per-op time of each precision (torch.profiler).

    .venv/bin/python benchmarks/adapter.py [--repeats 20] [--threads N] [--straightforward] [--profile]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import torch
from torch import nn

import fusion_adapter as fa
from fusion_adapter.precision import LowPrecisionWeights

PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}


def interleaved_medians(variants: dict[str, Callable[[], object]], repeats: int, warmup: int = 3) -> dict[str, float]:
    """Median seconds per call of each variant, the variants called in turn (so load hits them alike)."""
    for _ in range(warmup):
        for fn in variants.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(repeats):
        for name, fn in variants.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def standard_encoder(adapter: fa.FeatureFusionAdapter, batch_first: bool) -> nn.Module:
    """The adapter's layers as stock post-norm nn.TransformerEncoderLayers with the same weights.

    Seq-first is how DETR and ToMP write their encoders (nn.MultiheadAttention); batch-first lets
    nn.TransformerEncoder take PyTorch's fused inference path.
    """
    layers = [layer.to_standard().eval() for layer in adapter.encoder]
    if not batch_first:
        return nn.Sequential(*layers)
    cfg = adapter.config
    fast = nn.TransformerEncoderLayer(cfg.d_model, cfg.nhead, cfg.dim_feedforward, dropout=0.0, batch_first=True)
    encoder = nn.TransformerEncoder(fast, len(layers), enable_nested_tensor=False).eval()
    for target, source in zip(encoder.layers, layers):
        target.load_state_dict(source.state_dict())
    return encoder


def straightforward_forward(adapter, encoder, batch_first: bool, main, side):
    """Three tokens per pixel through the whole stock encoder; the query token's output read afterwards."""
    b, c, h, w = main.shape
    tokens = torch.stack([main.permute(0, 2, 3, 1).reshape(-1, c), side.permute(0, 2, 3, 1).reshape(-1, c),
                          adapter.query.expand(b * h * w, -1)])  # fmt: skip
    read = encoder(tokens.transpose(0, 1))[:, -1] if batch_first else encoder(tokens)[-1]
    out = adapter.phi(read)
    return adapter.out_norm(out.view(b, h, w, c).permute(0, 3, 1, 2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--straightforward", action="store_true", help="fp32 against the stock encoder (issue 2)")
    parser.add_argument("--profile", action="store_true", help="per-op time of each precision at batch 3")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    adapter = fa.FeatureFusionAdapter(main_dim=256, side_dims=(256,)).eval()
    low = LowPrecisionWeights(adapter, torch.bfloat16)
    flops = adapter.flops(18, 18)
    load = os.getloadavg()[0]
    print(f"torch {torch.__version__}, {args.threads} threads, load {load:.2f}; adapter FLOPs per frame: "
          f"{flops / 1e9:.3f} GFLOP; medians of {args.repeats}")  # fmt: skip
    print("| precision | batch | ms/frame | GFLOP/s | matmul GFLOP/s | % of matmul | speed-up over fp32 |")
    print("|---|---|---|---|---|---|---|")
    with torch.inference_mode():
        for batch in (1, 3):
            main_map, side_map = torch.randn(batch, 256, 18, 18), torch.randn(batch, 256, 18, 18)
            side_bf16 = side_map.bfloat16()
            reference = adapter(main_map, [side_map])
            cosine = torch.nn.functional.cosine_similarity(
                low(main_map, [side_bf16]).flatten(1), reference.flatten(1)
            ).min()
            n = round((flops * batch / 2) ** (1 / 3))
            mats = {name: (torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype))
                    for name, dtype in PRECISIONS.items()}  # fmt: skip
            variants = {
                "fp32": lambda m=main_map, s=side_map: adapter(m, [s]),
                "bf16": lambda m=main_map, s=side_bf16: low(m, [s]),
                **{f"mm-{name}": (lambda a=a, b=b: a @ b) for name, (a, b) in mats.items()},
            }
            times = interleaved_medians(variants, args.repeats)
            for name in PRECISIONS:
                per_frame = times[name] / batch
                rate, matmul = flops / per_frame, 2 * n**3 / times[f"mm-{name}"]
                speedup = times["fp32"] / times[name]
                print(f"| {name} | {batch} | {per_frame * 1e3:.1f} | {rate / 1e9:.0f} | {matmul / 1e9:.0f} | "
                      f"{100 * rate / matmul:.0f}% | {speedup:.2f}x |")  # fmt: skip
            print(f"<!-- batch {batch}: bf16 vs fp32 cosine per map >= {cosine:.6f} -->")
        if args.straightforward:
            straightforward(adapter, args.repeats)
        if args.profile:
            profile(adapter, low)
    print(f"load after: {os.getloadavg()[0]:.2f}")


def straightforward(adapter: fa.FeatureFusionAdapter, repeats: int) -> None:
    """fp32: ours against the same weights in the stock encoder, seq-first and batch-first (issue 2's table)."""
    print("\n| batch | ours ms/frame | seq-first ms/frame | speed-up | batch-first (fused path) ms/frame | speed-up |")
    print("|---|---|---|---|---|---|")
    encoders = {"seq-first": standard_encoder(adapter, False), "batch-first": standard_encoder(adapter, True)}
    for batch in (1, 3):
        maps = (torch.randn(batch, 256, 18, 18), torch.randn(batch, 256, 18, 18))
        ours = adapter(maps[0], [maps[1]])
        variants = {"ours": lambda m=maps: adapter(m[0], [m[1]])}
        for name, encoder in encoders.items():

            def run(e=encoder, first=name == "batch-first", m=maps):
                return straightforward_forward(adapter, e, first, *m)

            torch.testing.assert_close(run(), ours, atol=1e-4, rtol=1e-4)
            variants[name] = run
        times = {k: v / batch for k, v in interleaved_medians(variants, repeats).items()}
        print(f"| {batch} | {times['ours'] * 1e3:.1f} | {times['seq-first'] * 1e3:.1f} | "
              f"{times['seq-first'] / times['ours']:.2f}x | {times['batch-first'] * 1e3:.1f} | "
              f"{times['batch-first'] / times['ours']:.2f}x |")  # fmt: skip


def profile(adapter: fa.FeatureFusionAdapter, low: LowPrecisionWeights) -> None:
    """Self time per op of 10 calls at batch 3, in each precision."""
    from torch.profiler import profile as profiler

    main_map, side_map = torch.randn(3, 256, 18, 18), torch.randn(3, 256, 18, 18)
    for name, run in (("fp32", lambda: adapter(main_map, [side_map])),
                      ("bf16", lambda: low(main_map, [side_map.bfloat16()]))):  # fmt: skip
        for _ in range(3):
            run()
        with profiler() as prof:
            for _ in range(10):
                run()
        print(f"\n{name}, batch 3, 10 calls:")
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=14))


if __name__ == "__main__":
    main()
