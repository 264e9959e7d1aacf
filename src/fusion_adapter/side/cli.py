"""``fusion-adapter train-side --data ROOT --out DIR``: train a side branch on per-frame masks.

``--branch`` picks the network and what it reads (``fusion_adapter.side.training.BRANCHES``): the RGB
branches (trans2seg_tiny, trans2seg, camouflage_tiny) read ``img/``, ``color/`` or ``visible/`` frames, depth_tiny
the ``depth/`` frames (16-bit mm) of DepthTrack-style sequences, thermal_tiny the ``infrared/`` frames of
LasHeR-style ones.

``--out`` is the run folder, as for every command that trains: checkpoints/, ``train.log``, ``metrics.jsonl`` and
the product, ``<branch>.safetensors``. A folder that holds a run is refused unless ``--resume`` (continue a stopped
run, e.g. after Ctrl-C, exactly) or ``--restart`` (start over).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .. import options, threads


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    from ..data import dataset_kinds
    from .training import BRANCHES, SideTrainConfig

    defaults = SideTrainConfig()
    options.add_data(
        parser,
        "the sequences to train on: a TOTB-style root (<Class>/<Sequence>/img/00001.jpg + mask/00001.png), "
        "DepthTrack-style (<seq>/color/, depth/, mask/) or LasHeR-style (<seq>/visible/, infrared/, mask/)",
    )
    parser.add_argument("root", type=Path, nargs="?", help=argparse.SUPPRESS)  # the older spelling of --data
    parser.add_argument("--out", type=Path, required=True, help="run folder (the weights go to OUT/<branch>.safetensors)")
    parser.add_argument("--branch", choices=sorted(BRANCHES), default=defaults.branch)
    parser.add_argument(
        "--kind", choices=dataset_kinds(),
        help="dataset kind of --data (default: the branch's: totb for Trans2Seg, depthtrack for camouflage and depth, "
        "lasher for thermal)",
    )  # fmt: skip
    parser.add_argument(
        "--include", action="append", default=[], metavar="PATTERN",
        help="train only on sequences whose name matches this shell pattern (repeatable; a names: split)",
    )
    options.add_depth_form(parser, "depth branches' frames (clipped as the readers do)")
    parser.add_argument("--size", type=int, default=defaults.size, help="square training resolution (multiple of 16)")
    options.add_run_settings(parser, defaults)
    parser.add_argument("--val-fraction", type=float, default=defaults.val_fraction, help="share of sequences held out")
    parser.add_argument(
        "--frames-per-sequence", type=int, default=defaults.frames_per_sequence,
        help="frames taken evenly from each sequence (0: all)",
    )
    options.add_device(parser, default=defaults.device)
    options.add_resume(parser, "side-branch training")
    threads.add_argument(parser)
    options.add_quiet(parser)
    parser.add_argument("--json", action="store_true", help="print the result as JSON on the last line")


def run(args: argparse.Namespace) -> int:
    """Run the command; returns the exit status."""
    from ..errors import FusionAdapterError
    from .training import SideTrainConfig, train_side

    roots = [d.path for d in args.data] + ([args.root] if args.root is not None else [])
    if len(roots) != 1:
        raise FusionAdapterError(f"train-side trains on one folder: give --data ROOT once (got {len(roots)})")
    if args.root is not None:
        print(f"note: train-side ROOT is spelt --data {args.root} now")
    threads.apply(args)
    config = SideTrainConfig(
        branch=args.branch,
        size=args.size,
        **options.run_settings(args),
        val_fraction=args.val_fraction,
        frames_per_sequence=args.frames_per_sequence or None,
        device=args.device,
        kind=args.kind,
        include=tuple(args.include),
        depth_form=args.depth_form or "gray",
    )
    result = train_side(
        roots[0], args.out, config, resume=args.resume, restart=args.restart, progress=not args.quiet
    )
    print(f"saved {result.weights} (held-out mIoU {result.miou:.4f}, {result.seconds:.1f} s)")
    if args.json:
        print(json.dumps(result.to_dict()))
    return 0
