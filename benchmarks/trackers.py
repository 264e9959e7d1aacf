"""Online-tracking speed of every tracker family on this machine: plain vs fused, fp32 vs bf16.

Runs each registered tracker's real online tracker (crops, backbone, head or classifier, box
estimation, online updates; for the one-stream OSTrack the joint ViT on template and search, the
centre head and the Hann window) on a synthetic 480x640 sequence with random weights, every variant's
tracker interleaved frame by frame (so load from other processes hits them alike), and prints median
milliseconds per frame, frames per second, the ratio to the plain tracker and the time of ``initialize``.
Fused variants use the default adapter sized for the binding (``FeatureFusionAdapter.for_tracker``) with
the ``trans2seg_tiny`` side branch (``--side``; a branch that reads a second sensor, e.g. ``depth_tiny``,
gets frames stacked with a synthetic grey depth channel, the plain tracker their RGB), and are split
into the side branch (its call in the image hook), the adapter (its call in the feature hook) and the
tracker (the rest of the frame: backbone,
head, the tracker's own work and the hooks' bookkeeping); "fused - side / plain" is the cost of the
adapter alone against the plain tracker. With random weights, which frames a ToMP tracker finds
confident enough for its memory depends on the features, so plain and fused trackers would run their
heads on different numbers of memory frames; ``--steady`` (the default) takes every frame as found and
confident, so that every variant runs the head on a full memory (three frames for ToMP-50, as a trained
tracker does on an easy sequence). Variants (``--variants``):

- ``plain``: the frozen tracker; ``fused``: fused, fp32;
- ``fused-bf16``: the adapter and side branch in bf16 (``fa.attach(..., precision="bf16")``), the tracker fp32;
- ``plain-bf16-whole`` / ``fused-bf16-whole``: the whole tracker under autocast too (``autocast_tracker=True``).

    .venv/bin/python benchmarks/trackers.py [--frames 20] [--warmup 3] [--threads N]
        [--trackers tomp_tiny tomp50 ostrack_tiny ostrack256 ...] [--variants plain fused fused-bf16] [--channels-last]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
import torch

import fusion_adapter as fa
from fusion_adapter import precision as precisions

VARIANTS = ("plain", "fused", "fused-bf16", "plain-bf16-whole", "fused-bf16-whole")


def synthetic_frames(count: int, height: int = 480, width: int = 640) -> tuple[list[np.ndarray], tuple[float, ...]]:
    """A textured square moving over noise, and its first box; each frame H x W x 4: RGB, then a grey depth
    channel (the square nearer than the background), which only trackers reading aux channels get."""
    rng = np.random.default_rng(0)
    texture = rng.integers(128, 256, (64, 64, 3), dtype=np.uint8)
    frames = []
    for t in range(count):
        image = rng.integers(0, 80, (height, width, 4), dtype=np.uint8)
        x, y = 200 + 6 * t, 180 + 3 * t
        image[y:y + 64, x:x + 64, :3] = texture
        image[y:y + 64, x:x + 64, 3] = 240
        frames.append(image)
    return frames, (200.0, 180.0, 64.0, 64.0)


def frame_for(tracker: object, frame: np.ndarray) -> np.ndarray:
    """The channels ``tracker`` reads: RGB, plus the aux channels its side branches declare."""
    return frame[:, :, :3 + int(getattr(tracker, "aux_channels", 0))]


class PartTimer:
    """Seconds spent in the side branch and the adapter of one fused model, per frame."""

    def __init__(self, fused: fa.FusedModel) -> None:
        self.seconds = {"side": 0.0, "adapter": 0.0}
        hooks = fused.hooks
        for part, method in (("side", "_run_side"), ("adapter", "_run_adapter")):
            setattr(hooks, method, self._timed(part, getattr(hooks, method)))

    def _timed(self, part, fn):
        def run(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[part] += time.perf_counter() - start

        return run

    def take(self) -> dict[str, float]:
        taken, self.seconds = self.seconds, {"side": 0.0, "adapter": 0.0}
        return taken


@dataclass
class Variant:
    """One tracker of the comparison and the per-frame times it collects."""

    name: str
    tracker: object
    fused: fa.FusedModel | None = None
    frames: list[float] = field(default_factory=list)
    parts: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    init: float = 0.0
    timer: PartTimer | None = None


def steady(tracker: object) -> object:
    """A ToMP tracker that takes every frame as found and confident (its memory fills as a trained one's)."""
    inner = getattr(tracker, "tracker", tracker)
    if hasattr(inner, "_localize") and hasattr(inner.params, "conf_ths"):
        localize = inner._localize
        inner.params.conf_ths = float("-inf")
        inner._localize = lambda *args: ("normal", localize(*args)[1])
    return tracker


def build(name: str, variant: str, side_name: str, channels_last: bool) -> Variant:
    """The variant's tracker on its own network (same seed: same weights as every other variant's)."""
    torch.manual_seed(0)
    binding = fa.trackers.get(name)
    net = fa.trackers.create(name)
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
    whole = variant.endswith("-whole")
    precision = "bf16" if "bf16" in variant else "fp32"
    if variant.startswith("plain"):
        tracker = binding.tracker_factory(net)
        if whole:
            tracker = precisions.AutocastTracker(tracker, precisions.resolve(precision))
        return Variant(variant, tracker)
    side = fa.side_branches.create(side_name)
    if channels_last:
        side = side.to(memory_format=torch.channels_last)
    adapter = fa.FeatureFusionAdapter.for_tracker(binding, side)
    fused = fa.attach(net, adapter, side, tracker=name, precision=precision, autocast_tracker=whole)
    return Variant(variant, fused.online_tracker(), fused, timer=PartTimer(fused))


def measure(name: str, frames: list[np.ndarray], box, variants: list[str], side: str, channels_last: bool,
            steady_memory: bool = True, warmup: int = 3) -> list[Variant]:  # fmt: skip
    """Every variant's tracker on the same frames, interleaved frame by frame."""
    runs = [build(name, v, side, channels_last) for v in variants]
    if steady_memory:
        for run in runs:
            steady(run.tracker)
    for run in runs:
        start = time.perf_counter()
        run.tracker.initialize(frame_for(run.tracker, frames[0]), box)
        run.init = time.perf_counter() - start
        if run.fused is not None:
            run.timer.take()
    for index, frame in enumerate(frames[1:]):
        for run in runs:
            start = time.perf_counter()
            run.tracker.track(frame_for(run.tracker, frame))
            elapsed = time.perf_counter() - start
            parts = run.timer.take() if run.fused is not None else {}
            if index >= warmup:
                run.frames.append(elapsed)
                for part, seconds in parts.items():
                    run.parts[part].append(seconds)
    for run in runs:
        if run.fused is not None:
            run.fused.detach()
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frames per run (--warmup of them warm up)")
    parser.add_argument("--warmup", type=int, default=3, help="tracked frames left out of the medians (default 3)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument(
        "--trackers", nargs="+",
        default=["tomp_tiny", "dimp_tiny", "atom_tiny", "ostrack_tiny", "tomp50", "dimp50", "atom", "ostrack256"],
    )
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS[:3]), choices=VARIANTS)
    parser.add_argument("--side", default="trans2seg_tiny", help="side branch of the fused variants")
    parser.add_argument("--channels-last", action="store_true", help="networks in channels_last memory format")
    parser.add_argument("--no-steady", dest="steady", action="store_false",
                        help="let ToMP trackers decide their memory frames from the (random) scores")
    args = parser.parse_args()
    if not 0 <= args.warmup < args.frames - 1:
        parser.error(f"--warmup must leave at least one timed frame of the {args.frames - 1} tracked ones")
    if args.threads:
        torch.set_num_threads(args.threads)
    frames, box = synthetic_frames(args.frames)
    threads = torch.get_num_threads()
    print(f"torch {torch.__version__}, {threads} threads, {args.frames} frames of 480x640 ({args.warmup} warm-up), "
          f"side {args.side}, median per frame, load {os.getloadavg()[0]:.2f}"
          f"{', channels_last' if args.channels_last else ''}")
    print("| tracker | variant | ms/frame | FPS | / plain | side ms | adapter ms | tracker ms | "
          "(fused - side) / plain | init s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.trackers:
        runs = measure(name, frames, box, args.variants, args.side, args.channels_last, args.steady, args.warmup)
        plain = next((statistics.median(r.frames) for r in runs if r.name == "plain"), None)
        for run in runs:
            total = statistics.median(run.frames)
            ratio = f"{total / plain:.2f}" if plain else ""
            if run.fused is not None:
                side, adapter = (statistics.median(run.parts[p]) for p in ("side", "adapter"))
                # medians of per-frame splits: the tracker's share is the frame minus the two parts, per frame
                tracker = statistics.median(f - s - a for f, s, a in zip(run.frames, run.parts["side"],
                                                                          run.parts["adapter"]))  # fmt: skip
                without_side = statistics.median(f - s for f, s in zip(run.frames, run.parts["side"]))
                split = f"{side * 1e3:.1f} | {adapter * 1e3:.1f} | {tracker * 1e3:.1f} | "
                split += f"{without_side / plain:.2f}" if plain else ""
            else:
                split = " | | | "
            print(f"| {name} | {run.name} | {total * 1e3:.1f} | {1 / total:.2f} | {ratio} | {split} | {run.init:.2f} |")
    print(f"load after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
