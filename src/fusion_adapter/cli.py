"""The ``fusion-adapter`` command: demo | train | train-side | pretrain-tracker | eval | track | export | synth | list | vot.

Each sub-command lives beside the code it drives, in a module with ``add_arguments(parser)`` and
``run(args) -> int``; this file holds the table of commands and their one-line help, and imports only
the module of the command that runs, so ``--help`` and ``list`` stay fast.

Errors: a user mistake (any :class:`fa.FusionAdapterError`, a file that cannot be read or written)
prints ``error: <what and how to fix>`` on stderr and exits 1; a usage error exits 2 (argparse);
Ctrl-C exits 130 with one line. ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from types import ModuleType

from .errors import FusionAdapterError, StateError

#: name -> (module with add_arguments/run, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "fusion_adapter.demo",
        "run the bundled end-to-end demo: render, track, train the adapter, track fused, report",
    ),
    "train": (
        "fusion_adapter.train.cli",
        "train a fusion adapter from a recipe (a bundled name or a TOML file); --resume continues a stopped run",
    ),
    "train-side": (
        "fusion_adapter.side.cli",
        "train a side branch (trans2seg_tiny, trans2seg, camouflage_tiny, depth_tiny) on a dataset's masks",
    ),
    "pretrain-tracker": (
        "fusion_adapter.train.pretrain_cli",
        "pretrain a whole tracker network (e.g. the bundled tomp_tiny) on TOTB-layout sequences",
    ),
    "eval": (
        "fusion_adapter.eval.cli",
        "score result folders on a benchmark: SUC/PRE/NPRE table, attribute table, plots",
    ),
    "track": (
        "fusion_adapter.eval.track_cli",
        "run a registered tracker, plain or with a trained adapter, over a benchmark (resumable)",
    ),
    "export": (
        "fusion_adapter.export_cli",
        "export a saved adapter (directory from save_adapter / train) to ONNX, checked against onnxruntime",
    ),
    "synth": (
        "fusion_adapter.data.synthetic.cli",
        "render a synthetic benchmark of transparent and opaque objects (TOTB layout; RGB-D in DepthTrack's)",
    ),
    "list": ("fusion_adapter.list_cli", "list registered trackers, side branches, dataset kinds and bundled recipes (wildcards allowed)"),
    "vot": (
        "fusion_adapter.integrations.vot_cli",
        "serve a fused tracker to the VOT toolkit as a TraX tracker (rectangles and a confidence per frame)",
    ),
}

EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def command_module(name: str) -> ModuleType:
    """The module of command ``name``; a module that does not import is an error, never a missing command."""
    module_path = COMMANDS[name][0]
    try:
        return importlib.import_module(module_path)
    except ImportError as exc:
        raise StateError(
            f"the {name!r} command cannot load ({module_path}: {exc}); reinstall fusion-adapter "
            "(pip install -e . in a checkout) or install what the message names"
        ) from exc


def _chosen_command(argv: Sequence[str]) -> str | None:
    """The sub-command named on the command line (the first argument that is one), if any."""
    return next((arg for arg in argv if arg in COMMANDS), None)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; only ``command``'s module is imported to declare its options."""
    from . import __version__

    debug = argparse.ArgumentParser(add_help=False)
    debug.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks of errors")
    parser = argparse.ArgumentParser(
        prog="fusion-adapter",
        description="Train, evaluate and export fusion adapters for frozen visual object trackers.",
        parents=[debug],
    )
    parser.add_argument("--version", action="version", version=f"fusion-adapter {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        command_parser = sub.add_parser(name, help=help_text, description=help_text, parents=[debug])
        if name == command:
            module = command_module(name)
            module.add_arguments(command_parser)
            command_parser.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (see the module docstring)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        parser = build_parser(_chosen_command(argv))
        args = parser.parse_args(argv)
        args.command_line = argv  # what a command that prints how to rerun itself repeats (train's --resume)
        if args.command is None:
            parser.print_help()
            return EXIT_USAGE
        return int(args._run(args) or 0)
    except KeyboardInterrupt as exc:
        if debug:
            raise
        print(f"interrupted{': ' + str(exc) if str(exc) else ''}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (FusionAdapterError, OSError) as exc:
        if debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ERROR


def usage_error(message: str) -> None:
    """Stop a command for a misuse of its options: ``error: message`` on stderr, exit status 2."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(EXIT_USAGE)


if __name__ == "__main__":
    sys.exit(main())
