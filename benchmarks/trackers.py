"""Online-tracking speed of ToMP on this machine: plain vs fused (default adapter + trans2seg_tiny side branch).

Runs the real tracker (crop, backbone, head on the memory frames and the new crop, box decoding) on a
synthetic 480x640 sequence with random weights, plain and fused trackers interleaved frame by frame,
and prints frames per second and the per-frame overhead ratio fused / plain for tomp_tiny and tomp50.

    .venv/bin/python benchmarks/tomp.py [--frames 20] [--threads N] [--trackers tomp_tiny tomp50]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

import fusion_adapter as fa


def synthetic_frames(count: int, height: int = 480, width: int = 640) -> tuple[list[np.ndarray], tuple[float, ...]]:
    """A textured square moving over noise, and its first box."""
    rng = np.random.default_rng(0)
    texture = rng.integers(128, 256, (64, 64, 3), dtype=np.uint8)
    frames = []
    for t in range(count):
        image = rng.integers(0, 80, (height, width, 3), dtype=np.uint8)
        x, y = 200 + 6 * t, 180 + 3 * t
        image[y:y + 64, x:x + 64] = texture
        frames.append(image)
    return frames, (200.0, 180.0, 64.0, 64.0)


def measure(name: str, frames: list[np.ndarray], box, warmup: int = 3) -> tuple[float, float]:
    """Median seconds per frame (plain, fused), the two trackers interleaved frame by frame so that
    load from other processes hits both alike."""
    torch.manual_seed(0)
    binding = fa.trackers.get(name)
    net = fa.trackers.create(name)
    side = fa.side_branches.create("trans2seg_tiny")
    adapter = fa.FeatureFusionAdapter(main_dim=binding.feature_dim, side_dims=(side.feature_info[-1].channels,))
    fused_net = fa.attach(net, adapter, side, tracker=name)
    fused = binding.tracker_factory(fused_net)  # a FusedModel: the tracker puts the adapter in eval mode
    plain = binding.tracker_factory(net)
    with fused_net.disabled():
        plain.initialize(frames[0], box)
    fused.initialize(frames[0], box)
    plain_times, fused_times = [], []
    for index, frame in enumerate(frames[1:]):
        start = time.perf_counter()
        with fused_net.disabled():
            plain.track(frame)
        middle = time.perf_counter()
        fused.track(frame)
        end = time.perf_counter()
        if index >= warmup:
            plain_times.append(middle - start)
            fused_times.append(end - middle)
    fused_net.detach()
    return statistics.median(plain_times), statistics.median(fused_times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frames per run (3 of them warm up)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--trackers", nargs="+", default=["tomp_tiny", "tomp50"])
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    frames, box = synthetic_frames(args.frames)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {args.frames} frames of 480x640, median per frame")
    print(f"{'tracker':<10} {'plain ms':>9} {'plain FPS':>10} {'fused ms':>9} {'fused FPS':>10} {'fused/plain':>12}")
    for name in args.trackers:
        plain, fused = measure(name, frames, box)
        print(f"{name:<10} {plain * 1e3:9.1f} {1 / plain:10.2f} {fused * 1e3:9.1f} {1 / fused:10.2f} {fused / plain:12.2f}")


if __name__ == "__main__":
    main()
