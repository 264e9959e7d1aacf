"""The noise floor of a demo split: what a random change of the frozen features costs the frozen tracker.

    python benchmarks/noise_floor.py --out runs/r2-tomp --recipe benchmarks/recipes/tomp_tiny-r2-synthetic.toml \
        --distances 0.0003 0.001 --seeds 0 1 --adapters runs/r2-tomp/runs/tomp-gated-a0-seed0/adapter

An adapter that does no harm changes the features it fuses a little everywhere; whether a small change costs
anything on its own is what this measures. The recipe's frozen tracker tracks the split with Gaussian noise added
to the features at the binding's fusion point, scaled per image so that its cosine distance to the frozen features
is about ``distance`` (the anchor's measure, docs/training.md), drawn anew at every call from ``seed``. It is scored
against the frozen tracker's results of a ``benchmarks/results.py`` folder (``--out``: its rendered benchmark and
``results/baseline``); the noisy results go to ``OUT/noise/<distance>-seed<seed>`` and a table is printed.
``--adapters`` are trained adapters of that tracker: each tracks the split fused and the table gives the cosine
distance of its own change on the split's frames (mean, median and largest per-sequence mean), the size to look up
among the noise rows.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from fusion_adapter.errors import FusionAdapterError
from fusion_adapter.recipes import recipe_path


def add_noise(
    module: nn.Module, distance: float, seed: int, key: str | int | None = None
) -> torch.utils.hooks.RemovableHandle:
    """Hook ``module`` so that its (B,C,h,w) output, or the entry ``key`` of its dict or tuple output (the
    binding's ``feature_key``), gets noise at cosine distance ``distance`` per image."""
    scale = (2.0 * distance) ** 0.5  # 1 - cos(x, x + s |x| n/|n|) = s^2 / 2 for a small s and n orthogonal to x
    generator = torch.Generator().manual_seed(seed)

    def noisy(features: torch.Tensor) -> torch.Tensor:
        if not torch.is_tensor(features) or features.dim() != 4:
            raise FusionAdapterError("noise_floor needs a fusion point whose features are one (B,C,h,w) map")
        noise = torch.randn(features.shape, generator=generator).to(features)
        norms = features.flatten(1).norm(dim=1) / noise.flatten(1).norm(dim=1)
        return features + scale * noise * norms.view(-1, 1, 1, 1)

    def hook(module: nn.Module, args: tuple, output: Any) -> Any:
        if key is None:
            return noisy(output)
        if isinstance(output, dict):
            return {**output, key: noisy(output[key])}
        return type(output)(noisy(item) if index == key else item for index, item in enumerate(output))

    return module.register_forward_hook(hook)


def adapter_change(fused: nn.Module, sequences: list) -> list[float]:
    """Per sequence, the mean cosine distance between the fused features and the frozen ones while ``fused``
    tracks it (into a scratch folder, so that every sequence is tracked)."""
    import fusion_adapter as fa

    distances: list[float] = []

    def record(module: nn.Module, inputs: tuple, output: torch.Tensor) -> None:
        main = inputs[0].flatten(1).float()
        distances.extend((1.0 - F.cosine_similarity(output.flatten(1).float(), main, dim=1)).tolist())

    fused.adapter.register_forward_hook(record)
    tracker, per_sequence = fused.online_tracker(), []
    with tempfile.TemporaryDirectory() as scratch:
        for sequence in sequences:
            distances.clear()
            fa.eval.run_tracker(tracker, [sequence], Path(scratch), workers=1, threads=1, progress=False)
            per_sequence.append(statistics.mean(distances))
    return per_sequence


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="a benchmarks/results.py output folder")
    parser.add_argument("--recipe", required=True, help="the recipe whose frozen tracker was tracked there")
    parser.add_argument("--split", default="opaque", help="the demo split to track (default: opaque)")
    parser.add_argument("--distances", type=float, nargs="+", default=[0.0003, 0.001])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--adapters", type=Path, nargs="*", default=[], help="adapter folders to measure the change of")
    args = parser.parse_args()

    import fusion_adapter as fa
    from fusion_adapter import demo
    from fusion_adapter.spec import resolve_submodule
    from fusion_adapter.train import load_recipe

    torch.set_num_threads(1)
    recipe_file = recipe_path(args.recipe)
    baseline = args.out / "results" / "baseline"
    if not baseline.is_dir():
        raise SystemExit(f"{baseline} does not exist: run benchmarks/results.py --out {args.out} first")
    splits = demo.demo_splits(args.out / "synthetic", demo=demo.demo_benchmark(recipe_file))
    if args.split not in splits:
        raise SystemExit(f"--split {args.split!r} is not a split of this demo; choose one of {sorted(splits)}")
    sequences = splits[args.split]
    spec = load_recipe(recipe_file).tracker
    rows = []
    for distance in args.distances:
        for seed in args.seeds:
            tracker = fa.trackers.create_tracker(spec.name, **spec.factory_kwargs())
            point = fa.trackers.get(spec.name).hook_spec
            module = resolve_submodule(tracker.net, point.feature_module, "fusion point")
            add_noise(module, distance, seed, point.feature_key)
            tracker.provenance = {**tracker.provenance, "adapter": f"noise at cosine distance {distance}, seed {seed}"}
            results = args.out / "noise" / f"{distance}-seed{seed}"
            fa.eval.run_tracker(tracker, sequences, results, workers=1, threads=1, progress=False)
            scores = fa.eval.evaluate(sequences, {"frozen": baseline, "noisy": results}).trackers
            frozen = scores[0].per_sequence
            changes = {name: r.success_auc - frozen[name].success_auc for name, r in scores[1].per_sequence.items()}
            ranked = sorted(changes.items(), key=lambda kv: kv[1])[:3]
            worst = ", ".join(f"{name} {change:+.1f}" for name, change in ranked)
            rows.append(
                f"| {distance:g} | {seed} | {scores[0].overall.success_auc:.1f} | {scores[1].overall.success_auc:.1f} "
                f"| {scores[1].overall.success_auc - scores[0].overall.success_auc:+.1f} | {worst} |"
            )
    print(f"| cosine distance | noise seed | frozen {args.split} SUC | noisy SUC | dSUC | worst sequences |")
    print("|---:|---:|---:|---:|---:|---|")
    print("\n".join(rows))
    if args.adapters:
        print(f"\n| adapter | its change on {args.split} frames: mean | median | largest sequence |")
        print("|---|---:|---:|---:|")
    for adapter in args.adapters:
        per_sequence = adapter_change(fa.load_fused(adapter, **spec.factory_kwargs()), sequences)
        print(
            f"| {adapter} | {statistics.mean(per_sequence):.4f} | {statistics.median(per_sequence):.4f} "
            f"| {max(per_sequence):.4f} |"
        )


if __name__ == "__main__":
    main()
