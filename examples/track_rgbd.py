"""RGB-D tracking with a depth side branch: stacked frames in, frozen against fused, SUC and the F-score out.

Renders the synthetic RGB-D benchmark (DepthTrack layout, camouflaged targets), loads it as stacked
H x W x 4 frames (RGB + grey depth), attaches an adapter that fuses the bundled ``depth_tiny`` into the
bundled ``tomp_tiny``, tracks the test sequences frozen and fused, and scores both with OPE's SUC and the
long-term F-score. Pass ``--adapter`` to use a trained adapter (e.g. from ``fusion-adapter demo --recipe
tomp_tiny-depth-camouflage``, or ``make demo-rgbd``); without it a fresh, untrained adapter shows the plumbing.
Outputs go to ``--out`` (default ``runs/rgbd-example``).
Run: ``python examples/track_rgbd.py [--adapter runs/demo-rgbd/adapter-seed0/adapter]``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import fusion_adapter as fa
from fusion_adapter.data.synthetic import render_benchmark


@dataclass
class Report:
    """What the example measured: SUC and F-score (percent) per tracker, and the folders it wrote."""

    suc: dict[str, float]
    fscore: dict[str, float]
    results: dict[str, Path]


def main(
    out_dir: Path = Path("runs/rgbd-example"), preset: str = "rgbd-camo-mini", split: str = "videos:2",
    adapter_dir: Path | None = None,
) -> Report:
    render_benchmark(out_dir / "benchmark", preset=preset)
    sequences = list(fa.data.load_depthtrack(out_dir / "benchmark", split=split))
    print(f"{len(sequences)} sequences, frames {sequences[0].frame(0).shape}: {sequences[0].meta['aux']}")

    if adapter_dir is None:
        net = fa.trackers.create("tomp_tiny", pretrained=True)
        depth = fa.side_branches.create("depth_tiny", pretrained=True)
        adapter = fa.FeatureFusionAdapter.for_tracker("tomp_tiny", depth)
        fused = fa.attach(net, adapter, depth, tracker="tomp_tiny")
    else:
        fused = fa.load_fused(adapter_dir, pretrained=True)
    results = {"frozen": out_dir / "results" / "frozen", "fused": out_dir / "results" / "fused"}
    fa.eval.run_tracker(fa.trackers.create_tracker("tomp_tiny", pretrained=True), sequences, results["frozen"])
    fa.eval.run_tracker(fused.online_tracker(), sequences, results["fused"])

    evaluation = fa.eval.evaluate(sequences, results)
    print(fa.eval.summary_table(evaluation).to_text())
    longterm = fa.eval.evaluate_longterm(sequences, results)
    report = Report(
        suc={t.name: t.overall.success_auc for t in evaluation.trackers},
        fscore={name: 100 * r.fscore for name, r in longterm.results.items()},
        results=results,
    )
    print("F-score: " + ", ".join(f"{name} {value:.1f}" for name, value in report.fscore.items()))
    return report


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--out", type=Path, default=Path("runs/rgbd-example"), help="output folder (default: runs/rgbd-example)"
    )
    parser.add_argument("--preset", default="rgbd-camo-mini", help="synthetic RGB-D preset (default: rgbd-camo-mini)")
    parser.add_argument("--split", default="videos:2", help="sequences to track (default: videos:2, the test ones)")
    parser.add_argument("--adapter", type=Path, help="a trained adapter folder (default: a fresh adapter)")
    args = parser.parse_args(argv)
    if args.adapter is not None and not (args.adapter / "adapter.json").is_file():
        parser.error(f"--adapter {args.adapter}: no adapter.json there; pass the adapter folder a training run wrote")
    return args


if __name__ == "__main__":
    options = parse_args()
    main(options.out, options.preset, options.split, options.adapter)
