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


def standard_encoder(adapter: fa.FeatureFusionAdapter) -> nn.TransformerEncoder:
    """The adapter's layers as a stock post-norm nn.TransformerEncoder with the same weights."""
    cfg = adapter.config
    layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.nhead, cfg.dim_feedforward, dropout=0.0)
    encoder = nn.TransformerEncoder(layer, cfg.num_layers, enable_nested_tensor=False)
    for ours, theirs in zip(adapter.encoder, encoder.layers):
        with torch.no_grad():
            theirs.self_attn.in_proj_weight.copy_(ours.in_proj.weight)
            theirs.self_attn.in_proj_bias.copy_(ours.in_proj.bias)
        theirs.self_attn.out_proj.load_state_dict(ours.out_proj.state_dict())
        for name in ("linear1", "linear2", "norm1", "norm2"):
            getattr(theirs, name).load_state_dict(getattr(ours, name).state_dict())
    return encoder.eval()


def straightforward_forward(adapter, encoder, main, side):
    b, c, h, w = main.shape
    tokens = torch.stack([main.permute(0, 2, 3, 1).reshape(-1, c), side.permute(0, 2, 3, 1).reshape(-1, c),
                          adapter.query.expand(b * h * w, -1)])
    out = adapter.phi(encoder(tokens)[-1])
    return adapter.out_norm(out.view(b, h, w, c).permute(0, 3, 1, 2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    adapter = fa.FeatureFusionAdapter(main_dim=256, side_dims=(256,)).eval()
    encoder = standard_encoder(adapter)
    flops = adapter.flops(18, 18)
    print(f"torch {torch.__version__}, {args.threads} threads; adapter FLOPs per frame: {flops / 1e9:.3f} GFLOP")
    print("| batch | ours ms/frame | GFLOP/s | matmul GFLOP/s | % of matmul | straightforward ms/frame | speed-up |")
    print("|---|---|---|---|---|---|---|")
    with torch.inference_mode():
        for batch in (1, 3):
            main_map, side_map = torch.randn(batch, 256, 18, 18), torch.randn(batch, 256, 18, 18)
            ours = median_seconds(lambda: adapter(main_map, [side_map]), args.repeats) / batch
            plain = median_seconds(lambda: straightforward_forward(adapter, encoder, main_map, [side_map][0]), args.repeats) / batch
            n = round((flops * batch / 2) ** (1 / 3))
            a, b = torch.randn(n, n), torch.randn(n, n)
            matmul_rate = 2 * n**3 / median_seconds(lambda: a @ b, args.repeats)
            rate = flops / ours
            print(f"| {batch} | {ours * 1e3:.1f} | {rate / 1e9:.1f} | {matmul_rate / 1e9:.1f} | {100 * rate / matmul_rate:.0f}% "
                  f"| {plain * 1e3:.1f} | {plain / ours:.2f}x |")
            torch.testing.assert_close(adapter(main_map, [side_map]), straightforward_forward(adapter, encoder, main_map, side_map),
                                       atol=1e-4, rtol=1e-4)


if __name__ == "__main__":
    main()
