"""The ``fusion-adapter`` command: demo | train | train-side | pretrain-tracker | eval | track | export | synth | list.

Each sub-command lives beside the code it drives, in a module with ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``; this file only dispatches, so a command's
heavy imports happen when it runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

COMMANDS: dict[str, str] = {
    "demo": "fusion_adapter.demo",
    "train": "fusion_adapter.train.cli",
    "train-side": "fusion_adapter.side.cli",
    "pretrain-tracker": "fusion_adapter.trackers.tomp.pretrain_cli",
    "eval": "fusion_adapter.eval.cli",
    "track": "fusion_adapter.eval.track_cli",
    "export": "fusion_adapter.export_cli",
    "synth": "fusion_adapter.data.synthetic.cli",
    "list": "fusion_adapter.list_cli",
}


def _available_commands() -> dict[str, object]:
    modules = {}
    for name, module_path in COMMANDS.items():
        try:
            modules[name] = importlib.import_module(module_path)
        except ModuleNotFoundError as exc:
            if exc.name != module_path:
                raise
    return modules


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fusion-adapter",
        description="Train, evaluate and export fusion adapters for frozen visual object trackers.",
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"fusion-adapter {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in _available_commands().items():
        command_parser = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(command_parser)
        command_parser.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
