"""``fusion-adapter list``: the registered tracker bindings and side branches."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("pattern", nargs="?", default="*", help="shell-style wildcard, e.g. 'tomp*'")


def run(args: argparse.Namespace) -> int:
    import fusion_adapter as fa

    for title, registry in (("trackers", fa.trackers), ("side branches", fa.side_branches)):
        names = registry.list(args.pattern)
        print(f"{title}: {', '.join(names) if names else '(none)'}")
    return 0
