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

from .. import threads
from ..precision import PRECISIONS


def _data_root(text: str) -> tuple[str, str]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(
            f"expected NAME=PATH (a dataset name of the recipe and its folder), got {text!r}"
        )
    return name, path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recipe", help="a bundled recipe's name (fusion-adapter list shows them, e.g. tomp50-trans2seg) or a TOML file"
    )
    parser.add_argument("--out", type=Path, metavar="DIR", help="output directory (default: runs/<recipe name>)")
    parser.add_argument("--resume", action="store_true", help="continue the newest checkpoint in --out exactly")
    parser.add_argument(
        "--data", type=_data_root, action="append", default=[], metavar="NAME=PATH",
        help="root folder of the recipe's dataset NAME (repeatable), e.g. --data totb=/data/TOTB",
    )  # fmt: skip
    parser.add_argument(
        "--tracker-checkpoint",
        help="tracker weights (e.g. pytracking's tomp50.pth.tar); overrides the recipe's checkpoint and pretrained",
    )
    parser.add_argument(
        "--side-checkpoint",
        help="side-branch weights (safetensors or state dict); overrides the recipe's checkpoint and pretrained",
    )
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), help="override the recipe's device")
    parser.add_argument(
        "--precision", choices=PRECISIONS,
        help="override the recipe's precision (what the adapter and side branch train in; auto: bf16 where fast)",
    )  # fmt: skip
    parser.add_argument(
        "--autocast-tracker", action="store_true", default=None,
        help="the whole step under autocast in the precision, the frozen tracker too (recipe key autocast_tracker)",
    )  # fmt: skip
    threads.add_argument(parser)
    parser.add_argument(
        "--quiet", action="store_true", help="no progress bars or console log (the files are still written)"
    )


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
    from .loop import TrainingInterrupted, checkpoint_candidates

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
    from .recipe import check_data_roots, load_recipe
    from .trainer import TwoStepTrainer, build_fused

    argv = getattr(args, "command_line", None) or sys.argv[1:]  # cli.main records the arguments it parsed
    joined = False
    out: Path | None = None
    threads.apply(args)
    try:
        recipe = load_recipe(args.recipe, dict(args.data))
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
        result = trainer.fit(resume=args.resume)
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
