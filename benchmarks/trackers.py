"""Online-tracking speed of every tracker family on this machine: plain vs fused.

Runs each registered tracker's real online tracker (crops, backbone, head or classifier, box
estimation, online updates) on a synthetic 480x640 sequence with random weights, plain and fused
trackers interleaved frame by frame, and prints frames per second, the per-frame overhead ratio fused /
plain and the time of ``initialize``. The fused tracker uses the default adapter sized for the binding
(``FeatureFusionAdapter.for_tracker``) with the ``trans2seg_tiny`` side branch.

    .venv/bin/python benchmarks/trackers.py [--frames 20] [--threads N] [--trackers tomp_tiny dimp_tiny ...]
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


def measure(name: str, frames: list[np.ndarray], box, warmup: int = 3) -> tuple[float, float, float, float]:
    """Median seconds per frame (plain, fused) and seconds of initialize (plain, fused), the two trackers
    interleaved frame by frame so that load from other processes hits both alike."""
    torch.manual_seed(0)
    binding = fa.trackers.get(name)
    net = fa.trackers.create(name)
    side = fa.side_branches.create("trans2seg_tiny")
    adapter = fa.FeatureFusionAdapter.for_tracker(binding, side)
    fused_net = fa.attach(net, adapter, side, tracker=name)
    fused = binding.tracker_factory(fused_net)  # a FusedModel: the tracker puts the adapter in eval mode
    plain = binding.tracker_factory(net)
    start = time.perf_counter()
    with fused_net.disabled():
        plain.initialize(frames[0], box)
    middle = time.perf_counter()
    fused.initialize(frames[0], box)
    init_plain, init_fused = middle - start, time.perf_counter() - middle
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
    return statistics.median(plain_times), statistics.median(fused_times), init_plain, init_fused


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frames per run (3 of them warm up)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument(
        "--trackers", nargs="+", default=["tomp_tiny", "dimp_tiny", "atom_tiny", "tomp50", "dimp50", "atom"]
    )
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    frames, box = synthetic_frames(args.frames)
    threads = torch.get_num_threads()
    print(f"torch {torch.__version__}, {threads} threads, {args.frames} frames of 480x640, median per frame")
    print(
        f"{'tracker':<10} {'plain ms':>9} {'plain FPS':>10} {'fused ms':>9} {'fused FPS':>10} {'fused/plain':>12} "
        f"{'init plain s':>13} {'init fused s':>13}"
    )
    for name in args.trackers:
        plain, fused, init_plain, init_fused = measure(name, frames, box)
        print(
            f"{name:<10} {plain * 1e3:9.1f} {1 / plain:10.2f} {fused * 1e3:9.1f} {1 / fused:10.2f} "
            f"{fused / plain:12.2f} {init_plain:13.2f} {init_fused:13.2f}"
        )


if __name__ == "__main__":
    main()
