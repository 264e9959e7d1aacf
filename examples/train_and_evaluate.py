"""Train a fusion adapter with the two-step recipe, then score the frozen and the fused tracker.

Renders the synthetic TOTB-format benchmark, trains the adapter of
the bundled recipe ``tomp_tiny-synthetic`` (bundled tomp_tiny + trans2seg_tiny; only the adapter trains),
tracks the evaluation sequences with the frozen tracker (the fused one under ``disabled()``) and with
the fused tracker, and prints SUC / PRE / NPRE side by side. A second run reuses the rendered frames, the
trained adapter and the finished results. Run from the repository's root folder (outputs go to
``runs/train-and-evaluate``, which git ignores; a few minutes on a CPU):

    python examples/train_and_evaluate.py
    python examples/train_and_evaluate.py --preset tiny --pretraining-preset tiny \
        --recipe tests/data/demo-tiny.toml --out runs/train-and-evaluate-tiny                # a minute
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import fusion_adapter as fa
from fusion_adapter.data.synthetic import PRESETS, render_benchmark
from fusion_adapter.demo import PRETRAINING_PRESET, data_roots
from fusion_adapter.train import Recipe, TwoStepTrainer, build_fused, load_recipe

RECIPE = "tomp_tiny-synthetic"


def shrink(
    recipe: Recipe,
    epochs: int | None = None,
    samples_per_epoch: int | None = None,
    batch_size: int | None = None,
    num_workers: int | None = None,
) -> Recipe:
    """The recipe with every step cut to the given size (None keeps the recipe's value)."""
    changes = {"epochs": epochs, "samples_per_epoch": samples_per_epoch, "batch_size": batch_size}
    changes = {key: value for key, value in changes.items() if value is not None}
    steps = [dataclasses.replace(step, **changes) for step in recipe.steps]   # replace() re-validates
    data = recipe.data if num_workers is None else dataclasses.replace(recipe.data, num_workers=num_workers)
    return dataclasses.replace(recipe, steps=steps, data=data)


OUT = Path("runs/train-and-evaluate")


def main(
    out_dir: Path = OUT,
    preset: str = "totb-mini",
    recipe_path: str | Path = RECIPE,
    pretraining_preset: str = PRETRAINING_PRESET,
    benchmark: Path | None = None,
    eval_split: str = "totem-test",
    epochs: int | None = None,
    samples_per_epoch: int | None = None,
    batch_size: int | None = None,
    num_workers: int | None = None,
    progress: bool = True,
) -> fa.eval.Evaluation:
    """Render (unless ``benchmark`` is given), train, track frozen and fused, score; returns the scores."""
    if benchmark is None:
        benchmark = out_dir / "benchmark"
        render_benchmark(benchmark, preset=preset, progress=progress)

    # The recipe also trains on part of tomp_tiny's own training set (as TOTEM adds LaSOT): render it too.
    roots = data_roots(recipe_path, benchmark, out_dir / "tracker-pretraining", pretraining_preset)
    recipe = load_recipe(recipe_path, data_roots=roots)
    recipe = shrink(recipe, epochs, samples_per_epoch, batch_size, num_workers)
    fused = build_fused(recipe)
    run_dir = out_dir / "run"
    rerun = any((run_dir / "checkpoints").glob("*.safetensors"))   # a second run continues (or reuses) the first
    result = TwoStepTrainer(fused, recipe, out_dir=run_dir, progress=progress).fit(resume=rerun)
    print(f"adapter saved in {result.adapter_dir} after {result.steps} steps")

    sequences = fa.data.load_totb(benchmark, split=eval_split)
    results = {"tomp_tiny": out_dir / "results" / "frozen", "tomp_tiny+adapter": out_dir / "results" / "fused"}
    with fused.disabled():
        fa.eval.run_tracker(fused.online_tracker(), sequences, results["tomp_tiny"], progress=progress)
    fa.eval.run_tracker(fused.online_tracker(), sequences, results["tomp_tiny+adapter"], progress=progress)

    evaluation = fa.eval.evaluate(sequences, results, dataset_name=f"synthetic {eval_split}")
    print(fa.eval.summary_table(evaluation).to_text())
    return evaluation


def positive_int(text: str) -> int:
    """argparse type: an integer of at least 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options of the example."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT, help=f"output folder (default: {OUT})")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="totb-mini", help="synthetic benchmark size")
    parser.add_argument("--recipe", default=RECIPE, help=f"a bundled recipe or a file (default: {RECIPE})")
    parser.add_argument("--pretraining-preset", choices=sorted(PRESETS), default=PRETRAINING_PRESET,
                        help="preset of the tracker-pretraining sequences the recipe trains on")
    parser.add_argument("--eval-split", default="totem-test", help="sequences to score (docs/datasets.md splits)")
    parser.add_argument("--epochs", type=positive_int, help="epochs per step (default: the recipe's)")
    parser.add_argument("--samples-per-epoch", type=positive_int, help="triplets per epoch (default: the recipe's)")
    parser.add_argument("--batch-size", type=positive_int, help="batch size (default: the recipe's)")
    parser.add_argument("--num-workers", type=int, choices=range(0, 33), metavar="N", help="data loader workers")
    return parser.parse_args(argv)


if __name__ == "__main__":
    arguments = parse_args()
    main(
        arguments.out, arguments.preset, arguments.recipe, arguments.pretraining_preset,
        eval_split=arguments.eval_split, epochs=arguments.epochs,
        samples_per_epoch=arguments.samples_per_epoch, batch_size=arguments.batch_size,
        num_workers=arguments.num_workers,
    )
