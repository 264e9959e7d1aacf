"""The demo's tables of docs/results.md: the demo recipe and its ablations, each trained with several seeds.

    python benchmarks/results.py --out runs/results --seeds 0 1 2 --jobs 2
    python benchmarks/results.py --out runs/results-dimp --recipes dimp_tiny-synthetic --seeds 0 1 2
    python benchmarks/results.py --out runs/results-rgbd \
        --recipes tomp_tiny-depth-camouflage tomp_tiny-camouflage-rgb --seeds 0 1 2

Every run is the demo's own stages (``fusion_adapter.demo``) on the rendered benchmark the recipes train
on (``totb-mini``, or ``rgbd-camo-mini`` for the RGB-D recipes; and the ``tomp-pretrain-mini`` sequences
the recipes train on besides):
the frozen baseline is tracked once, then each recipe x seed trains an adapter and tracks the same
test sequences fused. Runs resume: finished adapters and result files are reused, so a stopped sweep
continues where it stopped. ``--jobs`` runs that many trainings side by side (one torch thread each).
Writes ``summary.json`` (every run's numbers) and ``summary.md`` (mean and sample standard deviation
over the seeds, and the change against the frozen baseline) in the output folder.
"""

from __future__ import annotations

import argparse
import json
import statistics
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from fusion_adapter.recipes import bundled_recipes, recipe_path

DEFAULT_RECIPES = [
    "tomp_tiny-synthetic",
    "tomp_tiny-synthetic-one-step",
    "tomp_tiny-synthetic-no-query",
    "tomp_tiny-synthetic-no-projection",
    "tomp_tiny-synthetic-ffn",
    "tomp_tiny-synthetic-side-only",
]
METRICS = ("suc", "pre", "npre")


def train_and_track(recipe: str, seed: int, out: Path) -> None:
    """One recipe x seed: train its adapter (or reuse it) and track the test sequences fused."""
    import torch

    from fusion_adapter import demo

    torch.set_num_threads(1)
    benchmark, recipe_file = out / "synthetic", recipe_path(recipe)
    splits = demo.demo_splits(benchmark, demo=demo.demo_benchmark(recipe_file))
    roots = demo.data_roots(recipe_file, benchmark, out / "tracker-pretraining")
    adapter = demo.train_adapter(recipe_file, roots, seed, out / "runs" / f"{recipe}-seed{seed}")
    demo.track_fused(recipe_file, adapter, splits, out / "results" / f"{recipe}-seed{seed}", workers=1)


def summarize(numbers: dict[str, dict], recipes: list[str], seeds: list[int], tracker: str, benchmark) -> str:
    """A markdown table: per recipe, mean +- sd over seeds of each score and its change against the frozen
    ``tracker``, on the splits of the demo ``benchmark`` (with the F-score where it is long-term)."""
    splits = [name for name, _ in benchmark.splits]
    metrics = METRICS + (("f",) if benchmark.longterm else ())
    changes = ("suc", "f") if benchmark.longterm else ("suc",)
    label = {"suc": "SUC", "pre": "PRE", "npre": "NPRE", "f": "F"}
    baseline = numbers["baseline"]
    header = ["recipe", *(f"{split} {label[m]}" for split in splits for m in metrics),
              *(f"{split} d{label[m]}" for split in splits for m in changes)]
    lines = ["| " + " | ".join(header) + " |", "|---" + "|---:" * (len(header) - 1) + "|"]
    lines.append(f"| frozen {tracker} | " + " | ".join(
        f"{baseline[split][m]:.1f}" for split in splits for m in metrics) + " |" + " |" * len(splits) * len(changes))
    for recipe in recipes:
        runs = [numbers[f"{recipe}-seed{seed}"] for seed in seeds]
        cells = [_mean_sd([run[split][m] for run in runs]) for split in splits for m in metrics]
        cells += [_mean_sd([run[s][m] - baseline[s][m] for run in runs], signed=True) for s in splits for m in changes]
        lines.append(f"| {recipe} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _mean_sd(values: list[float], signed: bool = False) -> str:
    mean = statistics.fmean(values)
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{mean:+.1f} ± {sd:.1f}" if signed else f"{mean:.1f} ± {sd:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/results"), help="output folder")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="adapter training seeds")
    parser.add_argument("--recipes", nargs="+", default=DEFAULT_RECIPES, help="bundled recipe names")
    parser.add_argument("--jobs", type=int, default=2, help="trainings run side by side")
    args = parser.parse_args()
    missing = [r for r in args.recipes if r not in bundled_recipes()]
    if missing:
        parser.error(f"no bundled recipe {missing[0]!r}; known recipes: {bundled_recipes()}")

    import torch

    from fusion_adapter import demo
    from fusion_adapter.fileio import atomic_write_text
    from fusion_adapter.train import load_recipe

    trackers = {load_recipe(r).tracker.name for r in args.recipes}
    if len(trackers) != 1:
        parser.error(f"the recipes of a sweep share one frozen baseline and so one tracker; got {sorted(trackers)}")
    benchmarks = {demo.demo_benchmark(recipe_path(r)) for r in args.recipes}
    if len(benchmarks) != 1:
        parser.error(f"the recipes of a sweep share one benchmark; got {sorted(b.preset for b in benchmarks)}")
    benchmark = benchmarks.pop()
    torch.set_num_threads(1)
    splits = demo.demo_splits(args.out / "synthetic", demo=benchmark)
    for recipe in args.recipes:   # render once, before the trainings start side by side
        demo.data_roots(recipe_path(recipe), args.out / "synthetic", args.out / "tracker-pretraining")
    baseline = args.out / "results" / "baseline"
    demo.track_baseline(recipe_path(args.recipes[0]), splits, baseline, workers=args.jobs)
    runs = [(recipe, seed) for recipe in args.recipes for seed in args.seeds]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for future in [pool.submit(train_and_track, r, s, args.out) for r, s in runs]:
            future.result()
    results = {"baseline": args.out / "results" / "baseline"}
    results.update({f"{r}-seed{s}": args.out / "results" / f"{r}-seed{s}" for r, s in runs})
    numbers = demo.score(splits, results, benchmark.longterm)
    atomic_write_text(args.out / "summary.json", json.dumps(numbers, indent=2) + "\n")
    table = summarize(numbers, args.recipes, args.seeds, trackers.pop(), benchmark)
    atomic_write_text(args.out / "summary.md", table)
    print(table)


if __name__ == "__main__":
    main()
