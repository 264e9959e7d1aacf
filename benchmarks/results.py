"""The demo's tables of docs/results.md: the demo recipe and its ablations, each trained with several seeds.

    python benchmarks/results.py --out runs/results --seeds 0 1 2 --jobs 2
    python benchmarks/results.py --out runs/results-dimp --recipes dimp_tiny-synthetic --seeds 0 1 2
    python benchmarks/results.py --out runs/results-rgbd \
        --recipes tomp_tiny-depth-camouflage tomp_tiny-camouflage-rgb --seeds 0 1 2
    python benchmarks/results.py --out runs/results-rgbt --recipes tomp_tiny-thermal --seeds 0 1 2

Every run is the demo's own stages (``fusion_adapter.demo``) on the rendered benchmark the recipes train
on (``totb-mini``, ``rgbd-camo-mini`` for the RGB-D recipes, ``rgbt-mini`` for the RGB-T one; and the
``tomp-pretrain-mini`` sequences the recipes train on besides):
the frozen baseline is tracked once, then each recipe x seed trains an adapter and tracks the same
test sequences fused. A recipe is a bundled name or a TOML file (a variant of a bundled recipe, ``base = ...``);
runs are named by the recipe's ``name``. Runs resume: finished adapters and result files are reused, so a stopped
sweep continues where it stopped. ``--jobs`` runs that many trainings side by side, each on ``--threads`` torch
threads (default 1). Writes ``summary.json`` (every run's numbers), ``summary.md`` (mean and sample standard
deviation over the seeds, and the change against the frozen baseline; LasHeR's SR change too on RGB-T) and
``times.json`` (wall seconds of each run's training and tracking) in the output folder.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from fusion_adapter.errors import FusionAdapterError
from fusion_adapter.recipes import recipe_path

DEFAULT_RECIPES = [
    "tomp_tiny-synthetic",
    "tomp_tiny-synthetic-one-step",
    "tomp_tiny-synthetic-no-query",
    "tomp_tiny-synthetic-no-projection",
    "tomp_tiny-synthetic-ffn",
    "tomp_tiny-synthetic-side-only",
]
METRICS = ("suc", "pre", "npre")


def train_and_track(recipe: str, seed: int, out: Path, threads: int) -> tuple[float, float]:
    """One recipe x seed: train its adapter (or reuse it) and track the test sequences fused; the wall seconds of
    the two (about 0 for what was reused)."""
    import torch

    from fusion_adapter import demo

    torch.set_num_threads(threads)
    benchmark, recipe_file = out / "synthetic", recipe_path(recipe)
    run = f"{run_name(recipe)}-seed{seed}"
    splits = demo.demo_splits(benchmark, demo=demo.demo_benchmark(recipe_file))
    roots = demo.data_roots(recipe_file, benchmark, out / "tracker-pretraining")
    started = time.perf_counter()
    adapter = demo.train_adapter(recipe_file, roots, seed, out / "runs" / run)
    trained = time.perf_counter()
    demo.track_fused(recipe_file, adapter, splits, out / "results" / run, workers=1, threads=threads)
    return trained - started, time.perf_counter() - trained


def run_name(recipe: str) -> str:
    """The name a recipe's runs and table row go by: its ``name``."""
    from fusion_adapter.train import load_recipe

    return load_recipe(recipe).name


def summarize(numbers: dict[str, dict], recipes: list[str], seeds: list[int], tracker: str, benchmark) -> str:
    """A markdown table: per recipe, mean +- sd over seeds of each score and its change against the frozen
    ``tracker``, on the splits of the demo ``benchmark`` (with the F-score where it is long-term)."""
    splits = [name for name, _ in benchmark.splits]
    metrics = METRICS + (("f",) if benchmark.longterm else ()) + (("pr", "npr", "sr") if benchmark.lasher else ())
    changes = ("suc",) + (("f",) if benchmark.longterm else ()) + (("sr",) if benchmark.lasher else ())
    label = {"suc": "SUC", "pre": "PRE", "npre": "NPRE", "f": "F", "pr": "PR", "npr": "NPR", "sr": "SR"}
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
    parser.add_argument("--recipes", nargs="+", default=DEFAULT_RECIPES, help="bundled recipe names or TOML files")
    parser.add_argument("--jobs", type=int, default=2, help="trainings run side by side")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each training and tracking job")
    args = parser.parse_args()
    try:
        names = [run_name(r) for r in args.recipes]
    except FusionAdapterError as exc:
        parser.error(str(exc))
    if len(set(names)) != len(names):
        parser.error(f"the recipes' names must differ (runs are named by them), got {names}")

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
    torch.set_num_threads(args.threads)
    splits = demo.demo_splits(args.out / "synthetic", demo=benchmark)
    for recipe in args.recipes:   # render once, before the trainings start side by side
        demo.data_roots(recipe_path(recipe), args.out / "synthetic", args.out / "tracker-pretraining")
    baseline = args.out / "results" / "baseline"
    demo.track_baseline(recipe_path(args.recipes[0]), splits, baseline, workers=args.jobs, threads=args.threads)
    runs = [(recipe, name, seed) for recipe, name in zip(args.recipes, names) for seed in args.seeds]
    times_file = args.out / "times.json"
    times = json.loads(times_file.read_text()) if times_file.is_file() else {}
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = {f"{n}-seed{s}": pool.submit(train_and_track, r, s, args.out, args.threads) for r, n, s in runs}
        for run, future in futures.items():
            train_s, track_s = future.result()
            if train_s > 1.0:   # reused runs keep the times they were made in
                times[run] = {"train_s": round(train_s, 1), "track_s": round(track_s, 1)}
    atomic_write_text(times_file, json.dumps(times, indent=2, sort_keys=True) + "\n")
    results = {"baseline": args.out / "results" / "baseline"}
    results.update({f"{n}-seed{s}": args.out / "results" / f"{n}-seed{s}" for _, n, s in runs})
    numbers = demo.score(splits, results, benchmark.longterm, benchmark.lasher)
    atomic_write_text(args.out / "summary.json", json.dumps(numbers, indent=2) + "\n")
    table = summarize(numbers, names, args.seeds, trackers.pop(), benchmark)
    atomic_write_text(args.out / "summary.md", table)
    print(table)


if __name__ == "__main__":
    main()
