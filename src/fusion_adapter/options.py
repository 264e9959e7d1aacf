"""The option groups the commands share, declared once so that every command says the same thing the same way.

- :func:`add_run_settings`: ``--epochs``, ``--batch-size``, ``--lr``, ``--weight-decay``, ``--seed`` of a training
  run, with the job's own defaults (``train/run.py``'s ``RunSettings``);
- :func:`add_data`: ``--data [NAME=]PATH`` (repeatable): a recipe's dataset NAME and its folder (``train``), or
  the folders a run trains on (``pretrain-tracker``, ``train-side``);
- :func:`add_weights`: ``--checkpoint PATH`` or ``--pretrained`` (the bundled weights), for the tracker network;
- :func:`add_device`: ``--device``;
- :func:`add_resume`: ``--resume`` / ``--restart`` for an output folder that already holds a run (refused
  otherwise: ``TrainingLoop.run``);
- :func:`add_quiet`: ``--quiet`` (no progress bars or console log; ``--no-progress`` is the same);
- :func:`add_depth_form`, :func:`add_infrared_form`: ``--depth-form`` / ``--infrared-form``, how a second
  sensor's frames are prepared; :func:`add_allow_sensor_mismatch`: ``--allow-sensor-mismatch``;
- precision (``--precision``, ``--autocast-tracker``): :func:`fusion_adapter.precision.add_arguments`;
  threads (``--threads``): :func:`fusion_adapter.threads.add_argument`.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

__all__ = [
    "DataArgument",
    "add_allow_sensor_mismatch",
    "add_data",
    "add_depth_form",
    "add_device",
    "add_infrared_form",
    "add_quiet",
    "add_resume",
    "add_run_settings",
    "add_weights",
]

DEPTH_FORMS: tuple[str, ...] = ("gray", "jet")
INFRARED_FORMS: tuple[str, ...] = ("gray", "rgb")


class DataArgument(tuple):
    """One ``--data [NAME=]PATH``: ``(name, path)``, the name None when only a folder is given."""

    @property
    def name(self) -> str | None:
        return self[0]

    @property
    def path(self) -> Path:
        return self[1]


def _data(text: str) -> DataArgument:
    name, sep, path = text.partition("=")
    if not sep:
        return DataArgument((None, Path(text)))
    if not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=PATH or PATH, got {text!r}")
    return DataArgument((name, Path(path)))


def add_data(parser: argparse.ArgumentParser, help_text: str, required: bool = False) -> None:
    """``--data [NAME=]PATH`` (repeatable); the values are :class:`DataArgument`\\ s in ``args.data``."""
    parser.add_argument(
        "--data", type=_data, action="append", default=[], required=required, metavar="[NAME=]PATH", help=help_text
    )


def add_run_settings(parser: argparse.ArgumentParser, defaults: Any, lr_help: str = "AdamW learning rate") -> None:
    """``--epochs``, ``--batch-size``, ``--lr``, ``--weight-decay`` and ``--seed``, defaulting to a job's settings
    (any object with those fields: ``PretrainConfig``, ``SideTrainConfig``)."""
    parser.add_argument("--epochs", type=int, default=defaults.epochs, help=f"epochs (default {defaults.epochs})")
    parser.add_argument(
        "--batch-size", type=int, default=defaults.batch_size, help=f"samples per step (default {defaults.batch_size})"
    )
    parser.add_argument("--lr", type=float, default=defaults.lr, help=f"{lr_help} (default {defaults.lr:g})")
    parser.add_argument(
        "--weight-decay", type=float, default=defaults.weight_decay,
        help=f"AdamW weight decay (default {defaults.weight_decay:g})",
    )  # fmt: skip
    parser.add_argument(
        "--seed", type=int, default=defaults.seed,
        help=f"seed of initialisation, sampling and augmentation; a seed gives the same run (default {defaults.seed})",
    )  # fmt: skip


def add_weights(parser: argparse.ArgumentParser, what: str = "the tracker network") -> None:
    """``--checkpoint PATH`` or ``--pretrained [RELEASE]``: the weights of ``what``."""
    weights = parser.add_mutually_exclusive_group()
    weights.add_argument(
        "--checkpoint", type=Path, help=f"weights of {what}: a pytracking .pth.tar or a .safetensors state dict"
    )
    weights.add_argument(
        "--pretrained", nargs="?", const=True, default=False, metavar="RELEASE",
        help=f"the weights of {what} bundled with the package; RELEASE (e.g. r1) picks an earlier release of them",
    )  # fmt: skip


def weights_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The network builder's keyword arguments for :func:`add_weights`' options (none: the builder's default)."""
    if args.checkpoint is not None:
        return {"checkpoint": args.checkpoint}
    return {"pretrained": args.pretrained} if args.pretrained else {}


def add_device(parser: argparse.ArgumentParser, default: str | None = "auto", default_help: str | None = None) -> None:
    """``--device``: where the networks compute."""
    parser.add_argument(
        "--device", default=default,
        help=f"torch device: auto (CUDA when available), cpu, cuda, cuda:1, ... (default {default_help or default})",
    )  # fmt: skip


def run_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The values of :func:`add_run_settings`' options, as the keyword arguments of a job's settings."""
    return {name: getattr(args, name) for name in ("epochs", "batch_size", "lr", "weight_decay", "seed")}


def add_resume(parser: argparse.ArgumentParser, what: str, discarded: str = "its checkpoints") -> None:
    """``--resume`` / ``--restart``: what to do with an output folder that already holds a run of ``what``
    (``discarded``: what a restart deletes)."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--resume", action="store_true", help=f"continue the {what} run in the output folder exactly where it stopped"
    )
    group.add_argument(
        "--restart", action="store_true", help=f"start the {what} run in the output folder over ({discarded} go)"
    )


def add_quiet(parser: argparse.ArgumentParser) -> None:
    """``--quiet`` (also spelt ``--no-progress``): no progress bars or console log; files are still written."""
    parser.add_argument(
        "--quiet", "--no-progress", dest="quiet", action="store_true",
        help="no progress bars or console log (the files are still written)",
    )  # fmt: skip


def add_depth_form(parser: argparse.ArgumentParser, what: str = "depth frames") -> None:
    """``--depth-form``: a depth frame as one grey channel or a JET colour map (3 channels)."""
    parser.add_argument(
        "--depth-form", choices=DEPTH_FORMS, default=None,
        help=f"{what}: one grey channel (gray) or a JET colour map, 3 channels (jet) "
        "(default: as the adapter was trained, else gray)",
    )  # fmt: skip


def add_infrared_form(parser: argparse.ArgumentParser, what: str = "infrared frames") -> None:
    """``--infrared-form``: an infrared frame as one grey channel or three."""
    parser.add_argument(
        "--infrared-form", choices=INFRARED_FORMS, default=None,
        help=f"{what}: one grey channel (gray) or three (rgb) (default: as the adapter was trained, else gray)",
    )  # fmt: skip


def add_allow_sensor_mismatch(parser: argparse.ArgumentParser, what: str) -> None:
    """``--allow-sensor-mismatch``: ``what`` (track, serve) another sensor or preparation than the adapter's."""
    parser.add_argument(
        "--allow-sensor-mismatch", action="store_true",
        help=f"{what} frames of another sensor or preparation than the adapter was trained on (checked by default)",
    )  # fmt: skip
