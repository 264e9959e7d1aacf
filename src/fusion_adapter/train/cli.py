"""``fusion-adapter train RECIPE.toml``: train an adapter as a recipe says (torchrun for several processes)."""

from __future__ import annotations

import argparse
from pathlib import Path


def _data_root(text: str) -> tuple[str, str]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(
            f"expected NAME=PATH (a dataset name of the recipe and its folder), got {text!r}"
        )
    return name, path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recipe", type=Path, help="recipe TOML file, e.g. adapters/tomp50-trans2seg.toml")
    parser.add_argument("--out", type=Path, metavar="DIR", help="output directory (default: runs/<recipe name>)")
    parser.add_argument("--resume", action="store_true", help="continue the newest checkpoint in --out exactly")
    parser.add_argument(
        "--data", type=_data_root, action="append", default=[], metavar="NAME=PATH",
        help="root folder of the recipe's dataset NAME (repeatable), e.g. --data totb=/data/TOTB",
    )  # fmt: skip
    parser.add_argument(
        "--tracker-checkpoint", help="tracker weights (e.g. pytracking's tomp50.pth.tar); overrides the recipe"
    )
    parser.add_argument(
        "--side-checkpoint", help="side-branch weights (safetensors or state dict); overrides the recipe"
    )
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), help="override the recipe's device")
    parser.add_argument(
        "--quiet", action="store_true", help="no progress bars or console log (the files are still written)"
    )


def run(args: argparse.Namespace) -> int:
    import torch.distributed as dist

    from . import distributed as ddp
    from .recipe import check_data_roots, load_recipe
    from .trainer import TwoStepTrainer, build_fused

    joined = False
    try:
        recipe = load_recipe(args.recipe, dict(args.data))
        if args.device:
            recipe.device = args.device
        if args.tracker_checkpoint:
            recipe.tracker.checkpoint = args.tracker_checkpoint
        if args.side_checkpoint:
            recipe.side.checkpoint = args.side_checkpoint
        check_data_roots(recipe)  # before building any network
        joined = ddp.init_from_env(recipe.device)
        device = ddp.local_device(recipe.device)
        out = args.out if args.out is not None else Path("runs") / recipe.name
        fused = build_fused(recipe, device)
        trainer = TwoStepTrainer(fused, recipe, out_dir=out, progress=not args.quiet)
        result = trainer.fit(resume=args.resume)
    finally:
        if joined and dist.is_initialized():
            dist.destroy_process_group()
    if result.adapter_dir is not None:
        losses = ", ".join(f"{k} {v:.4g}" for k, v in sorted(result.final_losses.items()))
        print(
            f"trained {result.epochs} epoch(s), {result.steps} step(s); "
            f"adapter saved to {result.adapter_dir} ({losses})"
        )
    return 0
