"""Where the RGB-D demo's gains come from: SUC change per kind of target (opaque or glass) in each test split.

    python benchmarks/rgbd_breakdown.py --out runs/results-rgbd

Reads a finished sweep of ``benchmarks/results.py`` over the RGB-D recipes (its rendered ``synthetic``
folder and ``results/``) and prints a markdown table: per group of test sequences, the frozen
tracker's SUC and, per recipe, the mean ± sd over seeds of the fused tracker's SUC change.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

RECIPES = ("tomp_tiny-depth-camouflage", "tomp_tiny-camouflage-rgb")
# rgbd-camo-mini's test sequences (index 2) by target kind: opaque classes are named Opaque*.
GROUPS = {
    "camouflaged opaque": "names:CamoOpaque*&videos:2",
    "camouflaged glass": "names:Camo*,!CamoOpaque*&videos:2",
    "ordinary opaque": "names:Opaque*&videos:2",
    "ordinary glass": "names:!Camo*,!Opaque*&videos:2",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/results-rgbd"), help="the sweep's output folder")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="adapter training seeds")
    args = parser.parse_args()

    import fusion_adapter as fa
    from fusion_adapter import demo

    dataset = fa.data.load_depthtrack(args.out / "synthetic")
    splits = {group: list(fa.data.apply_split(dataset, split)) for group, split in GROUPS.items()}
    runs = {"baseline": args.out / "results" / "baseline"}
    runs.update({f"{r}-seed{s}": args.out / "results" / f"{r}-seed{s}" for r in RECIPES for s in args.seeds})
    numbers = demo.score(splits, runs)
    print("| group | sequences | frozen SUC | " + " | ".join(f"{r} dSUC" for r in RECIPES) + " |")
    print("|---|---:|---:|" + "---:|" * len(RECIPES))
    for group, sequences in splits.items():
        frozen = numbers["baseline"][group]["suc"]
        cells = []
        for recipe in RECIPES:
            changes = [numbers[f"{recipe}-seed{s}"][group]["suc"] - frozen for s in args.seeds]
            spread = statistics.stdev(changes) if len(changes) > 1 else 0.0
            cells.append(f"{statistics.fmean(changes):+.1f} ± {spread:.1f}")
        print(f"| {group} | {len(sequences)} | {frozen:.1f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
