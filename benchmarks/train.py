"""Cost of one training step (tomp_tiny + trans2seg_tiny by default): frozen vs all trainable, fp32 vs bf16.

    python benchmarks/train.py --batch 8 --steps 6 --threads 2 [--precisions fp32 bf16] [--setups frozen full]
    python benchmarks/train.py --recipe tomp50-trans2seg --batch 2 --steps 3   # the paper's sizes

"frozen" is what the trainer does (only the adapter has gradients and optimizer state); "full" leaves
every parameter of tracker, side branch and adapter trainable (the naive setup), with the same
modules in the same modes, so the difference is the cost of gradients and optimizer state alone.
A precision is what the trainer's ``precision`` does: bf16 runs the adapter and the side branch under
autocast with float32 master weights and optimizer state, the frozen tracker in float32; bf16-whole is
``autocast_tracker = true`` (the whole step under autocast, the frozen tracker's weights cast once). Each
setup x precision runs in its own process, so that its peak memory (resident set size on CPU,
``torch.cuda.max_memory_allocated`` on CUDA) is its own; ``--rounds`` repeats the sequence of processes.
Data are random crops of the objective's shape: the step, not data loading, is measured. Reports
triplets per second (median step). Networks without a checkpoint in the recipe have random weights.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

RECIPE = "tomp_tiny-synthetic"


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(setup: str, precision: str, batch: int, steps: int, device: str, recipe_path: str) -> dict:
    """Time ``steps`` optimizer steps (after one warm-up step) and record the peak memory of the setup."""
    import torch

    import fusion_adapter as fa
    from fusion_adapter.precision import LowPrecisionWeights
    from fusion_adapter.train import build_fused, load_recipe

    recipe = load_recipe(recipe_path)
    fused = build_fused(recipe, device)
    whole = precision.endswith("-whole")
    fused.precision = precision.removesuffix("-whole")
    dtype = fused.precision.dtype
    weights = LowPrecisionWeights(fused.net, dtype, frozen_only=True, channels_last=True) if whole else None
    objective = fa.trackers.get(recipe.tracker.name).objective
    if setup == "full":
        for p in fused.parameters():
            p.requires_grad_(True)
    params = [p for p in fused.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-4, weight_decay=1e-4)
    size = objective.crop_size
    generator = torch.Generator().manual_seed(0)
    centre = torch.tensor([size / 2 - 16, size / 2 - 16, 32.0, 32.0])
    data = {
        "train_images": torch.rand(objective.num_train_frames, batch, 3, size, size, generator=generator),
        "test_images": torch.rand(objective.num_test_frames, batch, 3, size, size, generator=generator),
        "train_boxes": centre.expand(objective.num_train_frames, batch, 4).clone(),
        "test_boxes": (centre + torch.tensor([6.0, -4.0, 0.0, 0.0]))
        .expand(objective.num_test_frames, batch, 4)
        .clone(),
    }
    data = {k: v.to(device) for k, v in data.items()}
    fused.train()

    def step() -> None:
        with torch.autocast(fused.precision.device_type, dtype=dtype, enabled=whole):
            with weights.installed() if weights is not None else contextlib.nullcontext():
                loss = objective.loss(fused, data)["total"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    step()  # warm-up: allocator pools, optimizer state
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated() / 2**20
    else:
        base = _rss_mib()
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        step()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    if device.startswith("cuda"):
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    median = statistics.median(times)
    return {
        "setup": setup,
        "precision": fused.precision.name + ("-whole" if whole else ""),
        "trainable_params": sum(p.numel() for p in params),
        "step_s": median,
        "triplets_per_s": batch / median,
        "peak_mib": peak,
        "step_mib": peak - base,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8, help="triplets per step (default 8)")
    parser.add_argument("--steps", type=int, default=6, help="timed steps per setup (default 6)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    parser.add_argument("--recipe", default=RECIPE, help=f"recipe to build: a bundled name or a file (default {RECIPE})")
    parser.add_argument("--setups", nargs="+", default=["frozen", "full"], choices=("frozen", "full"))
    parser.add_argument("--precisions", nargs="+", default=["fp32"],
                        choices=("fp32", "bf16", "fp16", "auto", "bf16-whole", "fp16-whole"))  # fmt: skip
    parser.add_argument("--rounds", type=int, default=1, help="times the sequence of processes runs (default 1)")
    parser.add_argument("--worker", nargs=2, metavar=("SETUP", "PRECISION"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        import torch

        torch.set_num_threads(args.threads)
        setup, precision = args.worker
        print(json.dumps(measure(setup, precision, args.batch, args.steps, args.device, args.recipe)))
        return 0
    rows = []
    for round_ in range(1, args.rounds + 1):
        for setup in args.setups:
            for precision in args.precisions:
                command = [sys.executable, __file__, "--worker", setup, precision, "--batch", str(args.batch),
                           "--steps", str(args.steps), "--threads", str(args.threads), "--device", args.device,
                           "--recipe", args.recipe]  # fmt: skip
                load = os.getloadavg()[0]
                done = subprocess.run(command, capture_output=True, text=True, check=True)
                rows.append({"round": round_, "load": load, **json.loads(done.stdout.strip().splitlines()[-1])})
    print(f"{Path(args.recipe).stem}, batch {args.batch}, {args.device}, {args.threads} thread(s), median of "
          f"{args.steps} steps")  # fmt: skip
    print("| round | setup | precision | trainable params | step s | triplets/s | peak MiB | step MiB | load |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['round']} | {r['setup']} | {r['precision']} | {r['trainable_params']:,} | {r['step_s']:.3f} | "
              f"{r['triplets_per_s']:.2f} | {r['peak_mib']:.0f} | {r['step_mib']:.0f} | {r['load']:.1f} |")
    for round_ in range(1, args.rounds + 1):
        mine = {(r["setup"], r["precision"]): r for r in rows if r["round"] == round_}
        for setup in args.setups:
            fp32 = mine.get((setup, "fp32"))
            for other in ("bf16", "bf16-whole"):
                if fp32 and (row := mine.get((setup, other))):
                    speedup = fp32["step_s"] / row["step_s"]
                    print(f"round {round_}, {setup}: {other} step {speedup:.2f}x faster than fp32")
        frozen, full = mine.get(("frozen", "fp32")), mine.get(("full", "fp32"))
        if frozen and full:
            print(
                f"round {round_}, fp32: frozen vs full: {full['step_s'] / frozen['step_s']:.2f}x faster, "
                f"{full['step_mib'] / max(frozen['step_mib'], 1e-9):.2f}x less step memory, "
                f"{full['peak_mib'] - frozen['peak_mib']:.0f} MiB lower peak"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
