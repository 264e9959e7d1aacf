"""``fusion-adapter train-side ROOT --out side.safetensors``: train a side branch on per-frame masks.

``--branch`` picks the network and what it reads (``fusion_adapter.side.training.BRANCHES``): the RGB
branches (trans2seg_tiny, trans2seg, camouflage_tiny) read ``img/``, ``color/`` or ``visible/`` frames, depth_tiny
the ``depth/`` frames (16-bit mm) of DepthTrack-style sequences, thermal_tiny the ``infrared/`` frames of
LasHeR-style ones.

Checkpoints, ``train.log`` and ``metrics.jsonl`` go to ``<out stem>-run/`` beside the weights file;
``--resume`` continues a stopped run (Ctrl-C leaves a checkpoint) exactly.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .. import threads


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    from .training import BRANCHES, SideTrainConfig

    defaults = SideTrainConfig()
    parser.add_argument(
        "root", type=Path,
        help="TOTB-style root (<Class>/<Sequence>/img/00001.jpg + mask/00001.png), DepthTrack-style "
        "(<seq>/color/, depth/, mask/) or LasHeR-style (<seq>/visible/, infrared/, mask/)",
    )
    parser.add_argument("--out", type=Path, required=True, help="safetensors file to write (branch + seg_head.*)")
    parser.add_argument("--branch", choices=sorted(BRANCHES), default=defaults.branch)
    parser.add_argument(
        "--include", action="append", default=[], metavar="PATTERN",
        help="train only on sequences whose name (path under ROOT) matches this shell pattern (repeatable)",
    )
    parser.add_argument(
        "--depth-form", choices=("gray", "jet"), default=defaults.depth_form,
        help="depth branches: depth as 1 grey channel or 3 JET channels (clipped as the readers do)",
    )
    parser.add_argument("--size", type=int, default=defaults.size, help="square training resolution (multiple of 16)")
    parser.add_argument("--epochs", type=int, default=defaults.epochs)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--lr", type=float, default=defaults.lr)
    parser.add_argument("--weight-decay", type=float, default=defaults.weight_decay)
    parser.add_argument("--val-fraction", type=float, default=defaults.val_fraction, help="share of sequences held out")
    parser.add_argument(
        "--frames-per-sequence", type=int, default=defaults.frames_per_sequence,
        help="frames taken evenly from each sequence (0: all)",
    )
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--device", default=defaults.device, help="'auto' (CUDA when available), 'cpu', 'cuda', ...")
    parser.add_argument("--resume", action="store_true", help="continue the stopped run that writes --out exactly")
    threads.add_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars or console log")
    parser.add_argument("--json", action="store_true", help="print the result as JSON on the last line")


def run(args: argparse.Namespace) -> int:
    """Run the command; returns the exit status."""
    from ..errors import FusionAdapterError
    from .training import SideTrainConfig, train_side

    if args.out.is_dir() or args.out.suffix != ".safetensors":
        example = args.out / "side.safetensors" if args.out.is_dir() else args.out.with_suffix(".safetensors")
        raise FusionAdapterError(
            f"--out {args.out} must name the weights file to write, e.g. --out {example} (checked before training, "
            "not after it)"
        )
    threads.apply(args)
    config = SideTrainConfig(
        branch=args.branch,
        size=args.size,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        val_fraction=args.val_fraction,
        frames_per_sequence=args.frames_per_sequence or None,
        seed=args.seed,
        device=args.device,
        include=tuple(args.include),
        depth_form=args.depth_form,
    )
    result = train_side(args.root, args.out, config, resume=args.resume, progress=not args.no_progress)
    print(f"saved {result.path} (held-out mIoU {result.miou:.4f}, {result.seconds:.1f} s)")
    if args.json:
        print(json.dumps(result.to_dict()))
    return 0
