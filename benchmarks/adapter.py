"""Forward cost of the default FeatureFusionAdapter on one ToMP-50 frame (18x18x256 main + one side map).

Prints milliseconds per frame for batch 1 and 3, the FLOPs the module must do per frame, the rate
reached as a fraction of a plain float32 matrix multiply of the same FLOPs timed in the same run
(the practical roofline), and the speed-up over a straightforward implementation (the same weights
in a stock nn.TransformerEncoder over the three tokens, output read afterwards).

    .venv/bin/python benchmarks/adapter.py [--repeats 20] [--threads N]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch import nn

import fusion_adapter as fa


def median_seconds(fn, repeats: int) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def standard_encoder(adapter: fa.FeatureFusionAdapter, batch_first: bool) -> nn.Module:
    """The adapter's layers as stock post-norm nn.TransformerEncoderLayers with the same weights.

    Seq-first is how DETR and ToMP write their encoders (nn.MultiheadAttention); batch-first lets
    nn.TransformerEncoder take PyTorch's fused inference path.
    """
    layers = [layer.to_standard().eval() for layer in adapter.encoder]
    if not batch_first:
        return nn.Sequential(*layers)
    fast = nn.TransformerEncoderLayer(adapter.config.d_model, adapter.config.nhead, adapter.config.dim_feedforward,
                                      dropout=0.0, batch_first=True)
    encoder = nn.TransformerEncoder(fast, len(layers), enable_nested_tensor=False).eval()
    for target, source in zip(encoder.layers, layers):
        target.load_state_dict(source.state_dict())
    return encoder


def straightforward_forward(adapter, encoder, batch_first: bool, main, side):
    """Three tokens per pixel through the whole stock encoder; the query token's output read afterwards."""
    b, c, h, w = main.shape
    tokens = torch.stack([main.permute(0, 2, 3, 1).reshape(-1, c), side.permute(0, 2, 3, 1).reshape(-1, c),
                          adapter.query.expand(b * h * w, -1)])
    if batch_first:
        read = encoder(tokens.transpose(0, 1))[:, -1]
    else:
        read = encoder(tokens)[-1]
    out = adapter.phi(read)
    return adapter.out_norm(out.view(b, h, w, c).permute(0, 3, 1, 2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    adapter = fa.FeatureFusionAdapter(main_dim=256, side_dims=(256,)).eval()
    baselines = {"seq-first": standard_encoder(adapter, False), "batch-first": standard_encoder(adapter, True)}
    flops = adapter.flops(18, 18)
    print(f"torch {torch.__version__}, {args.threads} threads; adapter FLOPs per frame: {flops / 1e9:.3f} GFLOP")
    print("| batch | ours ms/frame | ours GFLOP/s | matmul GFLOP/s | % of matmul "
          "| seq-first ms/frame | speed-up | batch-first (fused path) ms/frame | speed-up |")
    print("|---|---|---|---|---|---|---|---|---|")
    with torch.inference_mode():
        for batch in (1, 3):
            main_map, side_map = torch.randn(batch, 256, 18, 18), torch.randn(batch, 256, 18, 18)
            ours_out = adapter(main_map, [side_map])
            ours = median_seconds(lambda: adapter(main_map, [side_map]), args.repeats) / batch
            n = round((flops * batch / 2) ** (1 / 3))
            a, b = torch.randn(n, n), torch.randn(n, n)
            matmul_rate = 2 * n**3 / median_seconds(lambda: a @ b, args.repeats)
            rate = flops / ours
            row = f"| {batch} | {ours * 1e3:.1f} | {rate / 1e9:.0f} | {matmul_rate / 1e9:.0f} | {100 * rate / matmul_rate:.0f}% "
            for name, encoder in baselines.items():
                batch_first = name == "batch-first"
                run = lambda: straightforward_forward(adapter, encoder, batch_first, main_map, side_map)  # noqa: E731
                torch.testing.assert_close(run(), ours_out, atol=1e-4, rtol=1e-4)
                plain = median_seconds(run, args.repeats) / batch
                row += f"| {plain * 1e3:.1f} | {plain / ours:.2f}x "
            print(row + "|")


if __name__ == "__main__":
    main()
