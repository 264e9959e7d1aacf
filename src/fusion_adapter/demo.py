"""``fusion-adapter demo`` (``make demo``): the whole method, end to end, on a CPU in minutes.

1. render the synthetic TOTB-format benchmark (``totb-mini``; reused when already there),
2. track its transparent test classes and its opaque sequences with the frozen, bundled ``tomp_tiny``,
3. train an adapter with the two-step recipe ``adapters/tomp_tiny-synthetic.toml`` on the training
   classes (only adapter weights move; the bundled ``trans2seg_tiny`` is the side branch),
4. track the same sequences with the fused tracker,
5. print SUC / PRE / NPRE side by side and the per-attribute table, write the report, plots, a
   qualitative strip and ``results.json``.

Every stage resumes: a second run reuses the rendered frames, finished result files and the adapter.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "run the bundled end-to-end demo: render, track, train the adapter, track fused, report"
DEFAULT_RECIPE = Path(__file__).resolve().parents[2] / "adapters" / "tomp_tiny-synthetic.toml"
# The first opaque sequence of each class is tested; the others join training, as LaSOT does in TOTEM.
OPAQUE_TEST_SPLIT = "classes:Opaque*&videos:1"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("demo-output"), help="output folder (default: demo-output)")
    parser.add_argument("--benchmark", type=Path, help="synthetic benchmark folder (default: OUT/synthetic)")
    parser.add_argument("--preset", default="totb-mini", help="synthetic preset to render (default: totb-mini)")
    parser.add_argument("--render-seed", type=int, default=0, help="seed of the rendered benchmark (default: 0)")
    parser.add_argument("--seed", type=int, default=0, help="training seed of the adapter (default: 0)")
    parser.add_argument("--recipe", type=Path, default=DEFAULT_RECIPE, help="adapter recipe (default: the repository's)")
    parser.add_argument("--workers", type=int, default=2, help="tracking worker processes (default: 2)")


def run(args: argparse.Namespace) -> int:
    import torch

    import fusion_adapter as fa
    from fusion_adapter.data.synthetic import render_benchmark
    from fusion_adapter.eval.qualitative import qualitative_strip
    from fusion_adapter.fileio import atomic_write_text
    from fusion_adapter.train import TwoStepTrainer, build_fused, load_recipe

    if not args.recipe.is_file():
        print(f"error: recipe {args.recipe} not found; pass --recipe adapters/tomp_tiny-synthetic.toml from a checkout")
        return 2
    out: Path = args.out
    benchmark = args.benchmark or out / "synthetic"
    torch.set_num_threads(1 if args.workers > 1 else torch.get_num_threads())

    print(f"[1/5] synthetic benchmark ({args.preset}, seed {args.render_seed}) in {benchmark}")
    render_benchmark(benchmark, preset=args.preset, seed=args.render_seed)
    dataset = fa.data.load_totb(benchmark)
    splits = {
        "transparent": [s for s in dataset if s.class_name in fa.data.TOTEM_TEST_CLASSES],
        "opaque": list(fa.data.apply_split(dataset, OPAQUE_TEST_SPLIT)),
    }
    everything = splits["transparent"] + splits["opaque"]
    results = {"baseline": out / "results" / "baseline", "fused": out / "results" / f"fused-seed{args.seed}"}

    print(f"[2/5] frozen tomp_tiny on {len(everything)} test sequences")
    baseline = fa.trackers.get("tomp_tiny").tracker_factory(fa.trackers.create("tomp_tiny", pretrained=True))
    fa.eval.run_tracker(baseline, everything, results["baseline"], workers=args.workers)

    adapter_dir = out / f"adapter-seed{args.seed}"
    if (adapter_dir / "adapter" / "adapter.json").is_file():
        print(f"[3/5] reusing the adapter in {adapter_dir / 'adapter'}")
    else:
        print(f"[3/5] training the adapter ({args.recipe.name}, seed {args.seed}) into {adapter_dir}")
        recipe = load_recipe(args.recipe, {"synthetic": str(benchmark)})
        recipe.seed = args.seed
        resume = any((adapter_dir / "checkpoints").glob("*"))
        trained = TwoStepTrainer(build_fused(recipe), recipe, out_dir=adapter_dir).fit(resume=resume)
        print(f"      final losses: {', '.join(f'{k} {v:.4g}' for k, v in sorted(trained.final_losses.items()))}")

    print("[4/5] fused tracker on the same sequences")
    fused = fa.load_fused(adapter_dir / "adapter", pretrained=True)
    fused.print_trainable_parameters()
    fa.eval.run_tracker(fused.online_tracker(), everything, results["fused"], workers=args.workers)

    print("[5/5] report")
    numbers: dict[str, dict[str, dict[str, float]]] = {name: {} for name in results}
    report_dir = out / "report"
    for split, sequences in splits.items():
        evaluation = fa.eval.evaluate(sequences, results, dataset_name=f"synthetic {split}")
        print()
        print(fa.eval.summary_table(evaluation).to_text())
        if split == "transparent":
            print()
            print(fa.eval.attribute_table(evaluation).to_text())
        fa.eval.write_report(evaluation, report_dir / split)
        for tracker in evaluation.trackers:
            numbers[tracker.name][split] = {
                "suc": round(tracker.overall.success_auc, 2),
                "pre": round(tracker.overall.precision, 2),
                "npre": round(tracker.overall.norm_precision, 2),
            }
    strip = qualitative_strip(_most_improved(splits["transparent"], results), results, report_dir / "qualitative.png")
    results_file = out / "results.json"
    atomic_write_text(results_file, json.dumps(numbers, indent=2) + "\n")
    gain = numbers["fused"]["transparent"]["suc"] - numbers["baseline"]["transparent"]["suc"]
    drift = numbers["fused"]["opaque"]["suc"] - numbers["baseline"]["opaque"]["suc"]
    print()
    print(f"transparent SUC {gain:+.1f} points with the adapter; opaque SUC {drift:+.1f} points")
    print(f"report, plots: {report_dir}/  qualitative strip: {strip}  numbers: {results_file}")
    return 0


def _most_improved(sequences, results, count: int = 4):
    """The transparent sequences where the fused tracker's success gained most (the figure-1 strip)."""
    import fusion_adapter as fa

    per_sequence = fa.eval.evaluate(sequences, results).trackers
    baseline, fused = per_sequence[0].per_sequence, per_sequence[1].per_sequence
    ranked = sorted(sequences, key=lambda s: fused[s.name].success_auc - baseline[s.name].success_auc, reverse=True)
    return ranked[:count]
