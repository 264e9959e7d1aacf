"""``fusion-adapter synth``: render a synthetic TOTB-, DepthTrack- or LasHeR-layout benchmark (and a contact sheet)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``fusion-adapter synth``."""
    from .presets import PRESETS

    parser.add_argument("--out", required=True, help="output folder (created; reruns resume it)")
    parser.add_argument("--preset", default="totb-mini", help=f"one of: {', '.join(PRESETS)} (default totb-mini)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives identical files")
    parser.add_argument("--classes", default=None, help="comma-separated class names to render (default: all)")
    parser.add_argument("--workers", type=int, default=None,
                        help="parallel render processes, each on one torch thread, so there is no --threads "
                             "(default: up to 2); the output does not depend on it")
    parser.add_argument("--contact-sheet", default=None, metavar="PATH", help="also write a PNG contact sheet")


def run(args: argparse.Namespace) -> int:
    """Render the benchmark; print where it went and how long it took."""
    from .benchmark import render_benchmark
    from .contact import contact_sheet

    classes = [c.strip() for c in args.classes.split(",") if c.strip()] if args.classes else None
    manifest = render_benchmark(args.out, preset=args.preset, seed=args.seed, classes=classes, workers=args.workers)
    count = len(manifest["sequences"])
    frames = sum(e["frames"] for e in manifest["sequences"])
    camouflaged = sum(bool(e.get("camouflage")) for e in manifest["sequences"])
    low_light = sum(e.get("condition") == "low-light" for e in manifest["sequences"])
    conditions = [f"{camouflaged} camouflaged"] * bool(camouflaged) + [f"{low_light} low-light"] * bool(low_light)
    extra = f" ({', '.join(conditions)})" if conditions else ""
    layout = {"depthtrack": " in DepthTrack's layout", "lasher": " in LasHeR's layout"}.get(manifest["format"], "")
    print(f"{count} sequences{extra}, {frames} frames in {args.out}{layout} "
          f"({manifest['rendered_this_run']} rendered in {manifest['render_seconds_this_run']:.1f} s)")
    if args.contact_sheet:
        print(f"contact sheet: {contact_sheet(args.out, args.contact_sheet)}")
    return 0
