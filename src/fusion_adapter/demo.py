"""``fusion-adapter demo`` (``make demo``): the whole method, end to end, on a CPU in minutes.

1. render the synthetic benchmark the recipe trains on (:data:`DEMO_BENCHMARKS`: ``totb-mini`` in TOTB's
   layout, ``rgbd-camo-mini``, RGB-D with camouflaged targets in DepthTrack's, or ``rgbt-mini``, RGB-T with
   low-light and camouflaged colour frames in LasHeR's) and, if the recipe uses them, the first sequences of
   tomp_tiny's own training set (``tomp-pretrain-mini``, the stand-in for LaSOT); both are reused when already
   there,
2. track its test splits (transparent / opaque, camouflaged / ordinary, or low-light / camouflaged / ordinary)
   with the recipe's frozen tracker (the bundled ``tomp_tiny`` for the default recipe),
3. train an adapter with the two-step recipe (default: the bundled ``tomp_tiny-synthetic``) on the
   training sequences (only adapter weights move; the recipe's side branch stays frozen),
4. track the same sequences with the fused tracker,
5. print SUC / PRE / NPRE side by side (and the long-term F-score where targets leave the view, LasHeR's
   PR / NPR / SR on the RGB-T benchmark), the per-attribute table of TOTB, write the report, plots, a
   qualitative strip and ``results.json``.

Outputs go to ``--out`` (default ``runs/demo``, or ``runs/demo-<recipe>`` for another recipe: a folder the
checkout ignores). Every stage resumes: a second run reuses the rendered frames, finished result files and the
adapter.
The stages are functions so that ``benchmarks/results.py`` can repeat them over seeds and ablations.
``--precision`` trains the adapter and runs the fused tracker's adapter and side branch in that precision
(``--autocast-tracker``: the frozen tracker too, in the baseline and the fused run); runs in another
precision than fp32 get folders of their own (``adapter-seed0-bf16``, ``results/fused-seed0-bf16``).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from . import precision as precisions
from . import threads
from .errors import FusionAdapterError

DEFAULT_RECIPE = "tomp_tiny-synthetic"
# Opaque sequences 1-3 of each class are tested; 4-6 join training, as LaSOT does in TOTEM.
OPAQUE_TEST_SPLIT = "classes:Opaque*&videos:1-3"
PRETRAINING_PRESET = "tomp-pretrain-mini"
Numbers = dict[str, dict[str, float]]


@dataclass(frozen=True)
class DemoBenchmark:
    """What the demo renders and scores for recipes whose ``synthetic`` data is of ``kind``: the preset, the
    test splits (name, split expression; all but the last are where the side branch should help, the last is
    where the tracker must stay as good as it was), whether targets leave the view (then the long-term F-score,
    from the trackers' confidences, is scored too) and whether LasHeR's PR / NPR / SR are scored beside SUC."""

    kind: str
    preset: str
    splits: tuple[tuple[str, str], ...]
    longterm: bool = False
    lasher: bool = False

    @property
    def gain_splits(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.splits[:-1])

    @property
    def gain_split(self) -> str:
        """The first split where the side branch should help (the attribute table and qualitative strip's)."""
        return self.splits[0][0]

    @property
    def keep_split(self) -> str:
        return self.splits[-1][0]


TOTB_DEMO = DemoBenchmark("totb", "totb-mini", (("transparent", "totem-test"), ("opaque", OPAQUE_TEST_SPLIT)))
# rgbd-camo-mini: sequences 1 of each class (ordinary and camouflaged) train, sequences 2 are tested.
RGBD_DEMO = DemoBenchmark(
    "depthtrack", "rgbd-camo-mini", (("camouflaged", "names:Camo*&videos:2"), ("ordinary", "names:!Camo*&videos:2")),
    longterm=True,
)
# rgbt-mini: sequences 1 of each class and condition train, sequences 2 are tested, by condition of the colour frames.
RGBT_DEMO = DemoBenchmark(
    "lasher", "rgbt-mini",
    (("low-light", "names:LowLight*&videos:2"), ("camouflaged", "names:Camo*&videos:2"),
     ("ordinary", "names:!LowLight*,!Camo*&videos:2")),
    lasher=True,
)  # fmt: skip
DEMO_BENCHMARKS = {demo.kind: demo for demo in (TOTB_DEMO, RGBD_DEMO, RGBT_DEMO)}


def demo_benchmark(recipe_path: Path) -> DemoBenchmark:
    """The benchmark of the recipe's ``synthetic`` data source (the folder the demo renders)."""
    from fusion_adapter.train import load_recipe

    kinds = {d.kind for d in load_recipe(recipe_path).data.datasets if d.data_key == "synthetic"}
    if len(kinds) != 1 or next(iter(kinds)) not in DEMO_BENCHMARKS:
        raise FusionAdapterError(
            f"recipe {recipe_path} must train on the 'synthetic' source of one of the kinds the demo renders "
            f"({', '.join(DEMO_BENCHMARKS)}); it has {sorted(kinds) or 'none'}"
        )
    return DEMO_BENCHMARKS[kinds.pop()]


def default_out(recipe: Path) -> Path:
    """Where the demo writes without ``--out``: ``runs/demo`` for the default recipe, ``runs/demo-<recipe>`` else."""
    from fusion_adapter.train import recipe_path

    default = recipe.resolve() == recipe_path(DEFAULT_RECIPE).resolve()
    return Path("runs") / ("demo" if default else f"demo-{recipe.stem}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", type=Path, help="output folder (default: runs/demo, or runs/demo-<recipe> for another recipe)"
    )
    parser.add_argument("--benchmark", type=Path, help="synthetic benchmark folder (default: OUT/synthetic)")
    parser.add_argument(
        "--pretraining-data", type=Path, help="tracker-pretraining sequences (default: OUT/tracker-pretraining)"
    )
    parser.add_argument(
        "--pretraining-preset", default=PRETRAINING_PRESET,
        help=f"preset of the tracker-pretraining sequences (default: {PRETRAINING_PRESET})",
    )
    parser.add_argument(
        "--preset",
        help="synthetic preset to render (default: the recipe's: totb-mini, rgbd-camo-mini for RGB-D, rgbt-mini for RGB-T)",
    )
    parser.add_argument("--render-seed", type=int, default=0, help="seed of the rendered benchmark (default: 0)")
    parser.add_argument("--seed", type=int, default=0, help="training seed of the adapter (default: 0)")
    parser.add_argument(
        "--recipe", default=DEFAULT_RECIPE,
        help=f"adapter recipe: a bundled name (fusion-adapter list) or a TOML file (default: {DEFAULT_RECIPE})",
    )  # fmt: skip
    parser.add_argument("--workers", type=int, default=2, help="tracking worker processes (default: 2)")
    threads.add_argument(
        parser, "1 for the training and for each tracking worker when there are several, as the recorded runs used; "
        "else torch's",
    )  # fmt: skip
    precisions.add_arguments(parser, "the adapter (training and tracking; overrides the recipe's) and side branch")


def demo_splits(
    benchmark: Path, preset: str | None = None, render_seed: int = 0, demo: DemoBenchmark = TOTB_DEMO
) -> dict[str, list]:
    """Render the benchmark (or reuse it; ``preset`` None is the demo benchmark's) and return its test splits."""
    import fusion_adapter as fa
    from fusion_adapter.data.synthetic import render_benchmark

    render_benchmark(benchmark, preset=preset or demo.preset, seed=render_seed)
    dataset = fa.data.load_dataset(demo.kind, benchmark)
    return {name: list(fa.data.apply_split(dataset, split)) for name, split in demo.splits}


def track_baseline(
    recipe_path: Path,
    splits: dict[str, list],
    results: Path,
    workers: int,
    precision: str = "fp32",
    threads: int | None = None,
) -> None:
    """Track every test sequence with the recipe's frozen tracker (finished sequences are kept); a reduced
    ``precision`` runs the whole tracker under autocast in it; ``threads`` per worker (default: the runner's)."""
    import fusion_adapter as fa
    from fusion_adapter.train import load_recipe

    spec = load_recipe(recipe_path).tracker
    tracker = fa.trackers.create_tracker(spec.name, **spec.factory_kwargs())
    resolved = precisions.resolve(precision)
    provenance = precisions.record(resolved, autocast_tracker=True)
    if resolved.reduced:
        tracker = precisions.AutocastTracker(tracker, resolved)
    sequences = [s for split in splits.values() for s in split]
    fa.eval.run_tracker(tracker, sequences, results, workers=workers, provenance=provenance, threads=threads)


def data_roots(
    recipe_path: Path, benchmark: Path, pretraining: Path, pretraining_preset: str = PRETRAINING_PRESET
) -> dict[str, str]:
    """The ``--data`` roots of the recipe's sources; renders the tracker-pretraining sequences if it uses them."""
    from fusion_adapter.data.synthetic import render_benchmark
    from fusion_adapter.train import load_recipe

    sources = {d.data_key for d in load_recipe(recipe_path).data.datasets}
    roots = {"synthetic": str(benchmark)}
    if "tracker-pretraining" in sources:
        render_benchmark(pretraining, preset=pretraining_preset)
        roots["tracker-pretraining"] = str(pretraining)
    unknown = sorted(sources - set(roots))
    if unknown:
        raise FusionAdapterError(
            f"recipe {recipe_path} trains on {unknown}, which the demo does not render; "
            f"its data sources must be among {sorted(roots)}"
        )
    return {key: root for key, root in roots.items() if key in sources}


def train_adapter(
    recipe_path: Path, roots: dict[str, str], seed: int, run_dir: Path, precision: str | None = None
) -> Path:
    """Train the recipe's adapter on ``roots`` with ``seed`` (resuming a stopped run); its folder.
    ``precision`` overrides the recipe's."""
    from fusion_adapter.train import TwoStepTrainer, build_fused, load_recipe

    adapter = run_dir / "adapter"
    if (adapter / "adapter.json").is_file():
        print(f"      reusing the adapter in {adapter}")
        return adapter
    recipe = load_recipe(recipe_path, roots)
    recipe.seed = seed
    if precision is not None:
        recipe.precision = precisions.check_precision(precision)
    resume = any((run_dir / "checkpoints").glob("*"))
    trained = TwoStepTrainer(build_fused(recipe), recipe, out_dir=run_dir).fit(resume=resume)
    print(f"      final losses: {', '.join(f'{k} {v:.4g}' for k, v in sorted(trained.final_losses.items()))}")
    return adapter


def track_fused(
    recipe_path: Path,
    adapter: Path,
    splits: dict[str, list],
    results: Path,
    workers: int,
    precision: str = "fp32",
    autocast_tracker: bool = False,
    threads: int | None = None,
) -> None:
    """Track every test sequence with the recipe's tracker fused with a trained adapter, the adapter and side
    branch in ``precision`` (``autocast_tracker``: the whole tracker); the records name the precision."""
    import fusion_adapter as fa
    from fusion_adapter.train import load_recipe

    network_kwargs = load_recipe(recipe_path).tracker.factory_kwargs()
    fused = fa.load_fused(adapter, precision=precision, autocast_tracker=autocast_tracker, **network_kwargs)
    fused.print_trainable_parameters()
    sequences = [s for split in splits.values() for s in split]
    fa.eval.run_tracker(fused.online_tracker(), sequences, results, workers=workers, threads=threads)


def score(
    splits: dict[str, list], results: dict[str, Path], longterm: bool = False, lasher: bool = False
) -> dict[str, Numbers]:
    """SUC / PRE / NPRE in percent per tracker and split: ``{tracker: {split: {"suc", "pre", "npre"}}}``; with
    ``longterm`` also the long-term F-score ``"f"`` (and its precision and recall), with ``lasher`` LasHeR's
    ``"pr"``, ``"npr"`` and ``"sr"``, in percent too."""
    import fusion_adapter as fa

    numbers: dict[str, Numbers] = {name: {} for name in results}
    for split, sequences in splits.items():
        for tracker in fa.eval.evaluate(sequences, results).trackers:
            overall = tracker.overall
            numbers[tracker.name][split] = {
                "suc": round(overall.success_auc, 2),
                "pre": round(overall.precision, 2),
                "npre": round(overall.norm_precision, 2),
            }
        if longterm:
            scored = fa.eval.evaluate_longterm(sequences, results)
            for name in results:
                lt = scored[name]
                numbers[name][split].update(
                    {"f": round(100 * lt.fscore, 2), "lt_pr": round(100 * lt.precision, 2),
                     "lt_re": round(100 * lt.recall, 2)}
                )
        if lasher:
            scored = fa.eval.evaluate_rgbt(sequences, results, convention="lasher")
            for name in results:
                numbers[name][split].update({k.lower(): round(100 * v, 2) for k, v in scored[name].as_dict().items()})
    return numbers


def run(args: argparse.Namespace) -> int:
    import torch

    import fusion_adapter as fa
    from fusion_adapter.eval.qualitative import qualitative_strip
    from fusion_adapter.fileio import atomic_write_text
    from fusion_adapter.train import load_recipe, recipe_path

    from .cli import usage_error

    try:
        args.recipe = recipe_path(args.recipe)
        demo = demo_benchmark(args.recipe)
    except FusionAdapterError as exc:
        usage_error(str(exc))
    preset = args.preset or demo.preset
    out: Path = args.out or default_out(args.recipe)
    benchmark = args.benchmark or out / "synthetic"
    pretraining = args.pretraining_data or out / "tracker-pretraining"
    # training and each tracking worker: --threads, else one with several workers (the runs docs/results.md
    # records; threads change the numbers slightly), else torch's
    torch.set_num_threads(args.threads or (1 if args.workers > 1 else torch.get_num_threads()))

    print(f"[1/5] synthetic benchmark ({preset}, seed {args.render_seed}) in {benchmark}; "
          f"tracker-pretraining sequences ({args.pretraining_preset}) in {pretraining} if the recipe uses them")
    try:
        roots = data_roots(args.recipe, benchmark, pretraining, args.pretraining_preset)
    except FusionAdapterError as exc:
        usage_error(str(exc))
    splits = demo_splits(benchmark, preset, args.render_seed, demo)
    precision = precisions.resolve(args.precision or load_recipe(args.recipe).precision)
    whole = args.autocast_tracker and precision.reduced
    suffix = "" if not precision.reduced else f"-{precision.name}" + ("-whole" if whole else "")
    baseline = "baseline" + (f"-{precision.name}-whole" if whole else "")
    results = {"baseline": out / "results" / baseline, "fused": out / "results" / f"fused-seed{args.seed}{suffix}"}
    tracker_name = load_recipe(args.recipe).tracker.name
    print(f"      precision: {precision.describe()} for the adapter and side branch"
          + (", and the whole tracker" if whole else ""))
    print(f"[2/5] frozen {tracker_name} on {sum(map(len, splits.values()))} test sequences")
    track_baseline(
        args.recipe, splits, results["baseline"], args.workers, precision.name if whole else "fp32", args.threads
    )
    run_dir = out / (f"adapter-seed{args.seed}" + (f"-{precision.name}" if precision.reduced else ""))
    print(f"[3/5] training the adapter ({args.recipe.stem}, seed {args.seed}) into {run_dir}")
    adapter = train_adapter(args.recipe, roots, args.seed, run_dir, precision.name)
    print("[4/5] fused tracker on the same sequences")
    track_fused(
        args.recipe, adapter, splits, results["fused"], args.workers, precision.name, args.autocast_tracker,
        args.threads,
    )  # fmt: skip

    print("[5/5] report")
    report_dir = out / "report"
    for split, sequences in splits.items():
        evaluation = fa.eval.evaluate(sequences, results, dataset_name=f"synthetic {split}")
        print()
        print(fa.eval.summary_table(evaluation).to_text())
        if demo is TOTB_DEMO and split == demo.gain_split:
            print()
            print(fa.eval.attribute_table(evaluation).to_text())
        if demo.lasher:
            print()
            print(fa.eval.metric_summary_table(fa.eval.evaluate_rgbt(
                sequences, results, convention="lasher", dataset_name=f"synthetic {split}")).to_text())  # fmt: skip
        fa.eval.write_report(evaluation, report_dir / split)
    numbers = score(splits, results, demo.longterm, demo.lasher)
    improved = _most_improved(splits[demo.gain_split], results)
    strip = qualitative_strip(improved, results, report_dir / "qualitative.png")
    results_file = out / "results.json"
    atomic_write_text(results_file, json.dumps(numbers, indent=2) + "\n")
    print()
    changes = []
    for split in (*demo.gain_splits, demo.keep_split):
        fused, frozen = numbers["fused"][split], numbers["baseline"][split]
        change = f"{split} SUC {fused['suc'] - frozen['suc']:+.1f}"
        if demo.longterm:
            change += f", F-score {fused['f'] - frozen['f']:+.1f}"
        if demo.lasher:
            change += ", " + ", ".join(f"{m.upper()} {fused[m] - frozen[m]:+.1f}" for m in ("pr", "npr", "sr"))
        changes.append(change + " points")
    print(f"with the adapter: {'; '.join(changes)}")
    print(f"report, plots: {report_dir}/  qualitative strip: {strip}  numbers: {results_file}")
    return 0


def _most_improved(sequences: list, results: dict[str, Path], count: int = 4) -> list:
    """The sequences where the fused tracker's success gained most (the figure-1 strip)."""
    import fusion_adapter as fa

    per_sequence = fa.eval.evaluate(sequences, results).trackers
    baseline, fused = per_sequence[0].per_sequence, per_sequence[1].per_sequence
    ranked = sorted(sequences, key=lambda s: fused[s.name].success_auc - baseline[s.name].success_auc, reverse=True)
    return ranked[:count]
