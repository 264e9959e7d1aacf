"""``fusion-adapter list``: the registered tracker bindings, side branches and dataset kinds, and the bundled
recipes."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("pattern", nargs="?", default="*", help="shell-style wildcard, e.g. 'tomp*'")


def run(args: argparse.Namespace) -> int:
    import fusion_adapter as fa
    from fusion_adapter.data import dataset_kinds
    from fusion_adapter.recipes import bundled_recipes

    for title, names in (
        ("trackers", fa.trackers.list(args.pattern)),
        ("side branches", fa.side_branches.list(args.pattern)),
        ("dataset kinds", dataset_kinds(args.pattern)),
        ("recipes", bundled_recipes(args.pattern)),
    ):
        print(f"{title}: {', '.join(names) if names else '(none)'}")
    return 0
