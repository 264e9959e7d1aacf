"""``fusion-adapter train RECIPE``: train an adapter as a recipe (a bundled name or a TOML file) says (torchrun too).

Ctrl-C ends with one line naming the checkpoint the run continues from and the exact command that
continues it (the same command line plus ``--resume``); the exit status is 130.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from .. import options, threads
from .. import precision as precisions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recipe", help="a bundled recipe's name (fusion-adapter list shows them, e.g. tomp50-trans2seg) or a TOML file"
    )
    parser.add_argument("--out", type=Path, metavar="DIR", help="output directory (default: runs/<recipe name>)")
    options.add_resume(parser, "training")
    options.add_data(parser, "the folder of the recipe's dataset NAME (repeatable), e.g. --data totb=/data/TOTB")
    parser.add_argument(
        "--tracker-checkpoint",
        help="tracker weights (e.g. pytracking's tomp50.pth.tar); overrides the recipe's checkpoint and pretrained",
    )
    parser.add_argument(
        "--side-checkpoint",
        help="side-branch weights (safetensors or state dict); overrides the recipe's checkpoint and pretrained",
    )
    options.add_device(parser, default=None, default_help="the recipe's device")
    precisions.add_arguments(parser, "the adapter and side branch train", default_help="the recipe's precision")
    threads.add_argument(parser)
    options.add_quiet(parser)


def _is_resume_flag(arg: str) -> bool:
    return len(arg) > 4 and "--resume".startswith(arg)  # argparse also takes --res, --resu, ...


def resume_command(argv: Sequence[str], program: str | None = None) -> str:
    """The command line that continues the run ``argv`` (the command's arguments, ``train`` included)
    started: the same arguments, plus ``--resume`` when they lack it, after the program as it was invoked."""
    args = list(argv)
    if not any(_is_resume_flag(a) for a in args):
        args.append("--resume")
    return f"{program or _program()} {shlex.join(args)}"


def _program() -> str:
    """How this process was started: the console script, ``python -m fusion_adapter.cli`` or torchrun."""
    from .. import cli

    world = os.environ.get("LOCAL_WORLD_SIZE") or os.environ.get("WORLD_SIZE")
    if world and world != "1":
        return f"torchrun --nproc-per-node {world} -m fusion_adapter.cli"
    launched = sys.argv[0] if sys.argv and sys.argv[0] not in ("", "-c", "-m") else None
    if launched is not None and Path(launched).resolve() == Path(cli.__file__).resolve():
        return f"{os.path.basename(sys.executable) or 'python'} -m fusion_adapter.cli"
    return "fusion-adapter"


def _interrupted(exc: KeyboardInterrupt, out: Path, argv: Sequence[str]) -> KeyboardInterrupt:
    """The one line Ctrl-C ends with: where the run's last checkpoint is and the command that continues it."""
    from .checkpoints import checkpoint_candidates
    from .interrupts import TrainingInterrupted

    checkpoint = getattr(exc, "checkpoint", None)
    if checkpoint is None:  # a second Ctrl-C stopped at once: the run continues from its last checkpoint
        candidates = checkpoint_candidates(out / "checkpoints")
        checkpoint = candidates[0] if candidates else None
    if checkpoint is None:
        again = f"{_program()} {shlex.join(a for a in argv if not _is_resume_flag(a))}"
        return TrainingInterrupted(
            f"training stopped before its first checkpoint, so there is nothing to resume; start again with: {again}",
            None,
        )
    return TrainingInterrupted(
        f"training stopped; the last checkpoint is {checkpoint}; continue exactly with: {resume_command(argv)}",
        checkpoint,
    )


def run(args: argparse.Namespace) -> int:
    import torch.distributed as dist

    from . import distributed as ddp
    from .recipe import RecipeError, check_data_roots, load_recipe
    from .trainer import TwoStepTrainer, build_fused

    argv = getattr(args, "command_line", None) or sys.argv[1:]  # cli.main records the arguments it parsed
    joined = False
    out: Path | None = None
    threads.apply(args)
    try:
        unnamed = [str(d.path) for d in args.data if d.name is None]
        if unnamed:
            raise RecipeError(
                f"--data {unnamed[0]} names no dataset; train takes --data NAME=PATH, NAME a dataset of the recipe"
            )
        recipe = load_recipe(args.recipe, {d.name: str(d.path) for d in args.data})
        if args.device:
            recipe.device = args.device
        if args.precision:
            recipe.precision = args.precision
        if args.autocast_tracker:
            recipe.autocast_tracker = True
        if args.tracker_checkpoint:
            recipe.tracker.use_checkpoint(args.tracker_checkpoint)
        if args.side_checkpoint:
            recipe.side.use_checkpoint(args.side_checkpoint)
        check_data_roots(recipe)  # before building any network
        joined = ddp.init_from_env(recipe.device)
        device = ddp.local_device(recipe.device)
        out = args.out if args.out is not None else Path("runs") / recipe.name
        fused = build_fused(recipe, device)
        trainer = TwoStepTrainer(fused, recipe, out_dir=out, progress=not args.quiet)
        result = trainer.fit(resume=args.resume, restart=args.restart)
    except KeyboardInterrupt as exc:
        if out is None:
            raise
        raise _interrupted(exc, out, argv) from None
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
