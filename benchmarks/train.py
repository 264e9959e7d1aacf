"""Cost of one training step with tomp_tiny + trans2seg_tiny: the frozen setup against everything trainable.

    python benchmarks/train.py --batch 8 --steps 6 --threads 2

"frozen" is what the trainer does (only the adapter has gradients and optimizer state); "full" leaves
every parameter of tracker, side branch and adapter trainable (the naive setup), with the same
modules in the same modes, so the difference is the cost of gradients and optimizer state alone.
Each setup runs in its own process, so that its peak memory (resident set size on CPU,
``torch.cuda.max_memory_allocated`` on CUDA) is its own. Data are random crops of the objective's
shape: the step, not data loading, is measured. Reports triplets per second (median step).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

RECIPE = Path(__file__).resolve().parents[1] / "adapters" / "tomp_tiny-synthetic.toml"


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(setup: str, batch: int, steps: int, device: str) -> dict:
    """Time ``steps`` optimizer steps (after one warm-up step) and record the peak memory of the setup."""
    import torch

    import fusion_adapter as fa
    from fusion_adapter.train import build_fused, load_recipe

    recipe = load_recipe(RECIPE)
    fused = build_fused(recipe, device)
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
    parser.add_argument("--worker", choices=("frozen", "full"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        import torch

        torch.set_num_threads(args.threads)
        print(json.dumps(measure(args.worker, args.batch, args.steps, args.device)))
        return 0
    rows = []
    for setup in ("frozen", "full"):
        command = [
            sys.executable,
            __file__,
            "--worker",
            setup,
            "--batch",
            str(args.batch),
            "--steps",
            str(args.steps),
            "--threads",
            str(args.threads),
            "--device",
            args.device,
        ]
        done = subprocess.run(command, capture_output=True, text=True, check=True)
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
    print(
        f"tomp_tiny + trans2seg_tiny, adapter of {RECIPE.name}, batch {args.batch}, {args.device}, "
        f"{args.threads} thread(s), median of {args.steps} steps"
    )
    print(f"{'setup':<8} {'trainable':>10} {'step s':>8} {'triplets/s':>11} {'peak MiB':>9} {'step MiB':>9}")
    for r in rows:
        print(
            f"{r['setup']:<8} {r['trainable_params']:>10,} {r['step_s']:>8.3f} {r['triplets_per_s']:>11.2f} "
            f"{r['peak_mib']:>9.0f} {r['step_mib']:>9.0f}"
        )
    frozen, full = rows
    print(
        f"frozen vs full: {full['step_s'] / frozen['step_s']:.2f}x faster, "
        f"{full['step_mib'] / max(frozen['step_mib'], 1e-9):.2f}x less step memory, "
        f"{full['peak_mib'] - frozen['peak_mib']:.0f} MiB lower peak"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
