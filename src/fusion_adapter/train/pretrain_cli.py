"""``fusion-adapter pretrain-tracker``: train a whole tracker network (not an adapter) on tracking sequences.

    fusion-adapter pretrain-tracker --tracker tomp_tiny --data data/tomp-pretrain --render-synthetic \\
        --out runs/tomp_tiny --threads 1

Works for every registered binding with a training objective. ``--render-synthetic`` first renders
the synthetic opaque training set (preset ``tomp-pretrain``) into the first ``--data`` folder,
resuming what is there. An ``--out`` that holds a run is refused unless ``--resume`` (continue it exactly)
or ``--restart`` (start over) is given, as for every command that trains.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import tomllib

from .. import options, threads


def _option(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` with VALUE a TOML literal (0.0, true, "text", [1, 2]); a bare word stays a string."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, tomllib.loads(f"value = {value}")["value"]
    except tomllib.TOMLDecodeError:
        return key, value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The command's options; defaults are those of :class:`PretrainConfig`."""
    from .pretrain import PretrainConfig

    d = PretrainConfig(tracker="")
    options.add_data(parser, "a TOTB-layout benchmark folder to train on (repeatable; NAME= labels it)", required=True)
    parser.add_argument(
        "--classes",
        nargs="+",
        default=["Opaque*"],
        metavar="PATTERN",
        help="class-name glob patterns to train on (default: Opaque*)",
    )
    parser.add_argument(
        "--render-synthetic",
        action="store_true",
        help="first render the synthetic opaque training set (preset tomp-pretrain) into the first --data",
    )
    parser.add_argument("--render-seed", type=int, default=0, help="seed of the rendered training set (default 0)")
    parser.add_argument("--out", type=Path, required=True, help="run folder: checkpoints, final weights and sidecar")
    parser.add_argument(
        "--tracker", required=True, help="tracker binding whose network trains, e.g. tomp_tiny (fusion-adapter list)"
    )
    options.add_run_settings(parser, d, "peak AdamW learning rate, after the warm-up")
    parser.add_argument("--samples-per-epoch", type=int, default=d.samples_per_epoch)
    parser.add_argument("--warmup-steps", type=int, default=d.warmup_steps)
    parser.add_argument(
        "--final-lr-fraction",
        type=float,
        default=d.final_lr_fraction,
        help="learning rate at the end of the cosine decay, as a fraction of --lr",
    )
    parser.add_argument("--max-gap", type=int, default=d.max_gap, help="frames a training triplet may span")
    parser.add_argument(
        "--objective-option",
        type=_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="replace a field of the binding's objective (repeatable), e.g. giou_smooth=0.0",
    )
    parser.add_argument(
        "--network-option",
        type=_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="keyword for the binding's network builder (repeatable), e.g. dropout=0.0",
    )
    parser.add_argument(
        "--init-weights", type=Path, metavar="FILE",
        help="start from the tensors of this safetensors file that fit the network (e.g. another tracker's backbone)",
    )  # fmt: skip
    parser.add_argument(
        "--freeze", action="append", default=[], metavar="MODULE",
        help="keep this module (dotted path, e.g. feature_extractor) as it is: no gradients, eval mode (repeatable)",
    )  # fmt: skip
    parser.add_argument("--workers", type=int, default=d.num_workers, help="DataLoader worker processes")
    threads.add_argument(parser)
    options.add_resume(parser, "pretraining")
    parser.add_argument(
        "--stop-after",
        type=int,
        default=None,
        metavar="EPOCHS",
        help="stop after this many epochs in this call (continue with the same command plus --resume)",
    )
    options.add_quiet(parser)


def run(args: argparse.Namespace) -> int:
    """Render (optionally) and load the data, pretrain, and print where the weights went."""
    from ..data import load_totb
    from ..data.synthetic import render_benchmark
    from ..errors import MissingFileError
    from .pretrain import PRETRAIN_PRESET, PretrainConfig, pretrain, select_classes

    if args.render_synthetic:
        render_benchmark(args.data[0].path, preset=PRETRAIN_PRESET, seed=args.render_seed, progress=not args.quiet)
    datasets = []
    for name, root in args.data:
        if not root.is_dir():
            raise MissingFileError(
                f"--data {root}: no such folder; render one with --render-synthetic or give a TOTB-layout root"
            )
        datasets.append(select_classes(load_totb(root), args.classes, name=name or f"totb:{root}"))
    config = PretrainConfig(
        tracker=args.tracker,
        **options.run_settings(args),
        samples_per_epoch=args.samples_per_epoch,
        warmup_steps=args.warmup_steps,
        final_lr_fraction=args.final_lr_fraction,
        max_gap=args.max_gap,
        objective_options=dict(args.objective_option),
        network_options=dict(args.network_option),
        init_weights=None if args.init_weights is None else str(args.init_weights),
        freeze=list(args.freeze),
        num_workers=args.workers,
        threads=args.threads,
    )
    for dataset in datasets:
        print(dataset.summary().splitlines()[0])
    started = time.perf_counter()
    result = pretrain(
        datasets, args.out, config, resume=args.resume, restart=args.restart, progress=not args.quiet,
        stop_after=args.stop_after,
    )  # fmt: skip
    if not result.complete:
        print(f"stopped after epoch {result.epochs} of {config.epochs}; continue with the same command plus --resume")
        return 0
    last = result.info["history"][-1] if result.info["history"] else {}
    print(
        json.dumps(
            {
                "weights": str(result.weights),
                "sidecar": str(result.sidecar),
                "epochs": result.info["epochs"],
                "wall_seconds_total": result.info["wall_seconds"],
                "wall_seconds_this_call": round(time.perf_counter() - started, 1),
                "last_epoch": last,
            },
            indent=1,
        )
    )
    return 0
