"""``fusion-adapter eval``: score existing result folders on a benchmark and write a report.

``--metric ope`` (default) gives SUC / PRE / NPRE and the attribute table; ``longterm`` VOT's precision /
recall / F-score (it reads ``<sequence>_confidence.txt`` too); ``lasher`` and ``rgbt234`` the RGB-T
toolkit's PR / NPR / SR and MPR / MSR.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .. import options
from ..cli import usage_error

if TYPE_CHECKING:
    from ..data.dataset import Dataset
    from .report import Table
    from .results import Evaluation, MetricEvaluation

METRICS: tuple[str, ...] = ("ope", "longterm", "lasher", "rgbt234")


def _result_set(text: str) -> tuple[str, Path]:
    name, sep, folder = text.partition("=")
    if not sep:
        return Path(text).name, Path(text)
    if not name or not folder:
        raise argparse.ArgumentTypeError(f"expected NAME=DIR or DIR, got {text!r}")
    return name, Path(folder)


def add_dataset_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that name a benchmark: shared by ``eval`` and ``track``."""
    from ..data.readers import dataset_kinds

    parser.add_argument("--dataset-root", required=True, type=Path, help="benchmark folder (or video/image folder)")
    parser.add_argument("--dataset", default="totb", choices=dataset_kinds(), help="dataset layout (default: totb)")
    parser.add_argument("--split", help="named split: totem-train, totem-test, videos:1-10, ... (default: all)")
    parser.add_argument("--subset", help="GOT-10k subset folder: train, val or test")
    options.add_depth_form(parser, "depthtrack / vot-rgbd depth frames")
    options.add_infrared_form(parser, "lasher / rgbt234 infrared frames")
    parser.add_argument("--on-error", default="raise", choices=("raise", "skip"), help="bad sequences: stop or skip")


#: Dataset kinds without named splits (one folder, one video), and the kinds each second-sensor option is for.
_UNSPLIT = ("folder", "video")
_SENSOR_OPTIONS = {
    "depth_form": ("depth", ("depthtrack", "vot-rgbd")),
    "infrared_form": ("thermal", ("lasher", "rgbt234")),
}


def load_dataset_from_args(args: argparse.Namespace, sensor: Mapping[str, Any] | None = None):  # -> Dataset
    """The dataset the options of :func:`add_dataset_arguments` name; SystemExit(2) with a message on misuse.
    ``sensor``: what the tracker expects (an adapter's record), whose preparation of its modality the frames get
    unless a form option says otherwise."""
    from ..data.readers import load_dataset
    from ..sensor import preparation

    reader_options: dict[str, object] = {"on_error": args.on_error}
    if args.dataset not in _UNSPLIT:
        reader_options["split"] = args.split
    elif args.split:
        usage_error(f"--split applies to benchmarks of several sequences, not {args.dataset}")
    for option, (reader_option, kinds) in _SENSOR_OPTIONS.items():
        form = getattr(args, option, None)
        if form is not None and args.dataset not in kinds:
            usage_error(f"--{option.replace('_', '-')} is for {' and '.join(kinds)}, not {args.dataset}")
        prepared = preparation(sensor, reader_option, form) if args.dataset in kinds else {}
        if prepared:
            reader_options[reader_option] = prepared
    if args.subset:
        if args.dataset != "got10k":
            usage_error("--subset is for GOT-10k (train, val or test)")
        reader_options["subset"] = args.subset
    dataset = load_dataset(args.dataset, args.dataset_root, **reader_options)
    if not getattr(args, "quiet", False):
        print(dataset.summary())
    return dataset


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .metrics import CONVENTIONS

    add_dataset_arguments(parser)
    parser.add_argument(
        "--results", required=True, nargs="+", type=_result_set, metavar="NAME=DIR",
        help="result folders of <sequence>.txt files; NAME defaults to the folder name",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, help="write markdown/CSV tables and PNG plots here")
    parser.add_argument(
        "--metric", default="ope", choices=METRICS,
        help="ope (SUC/PRE/NPRE, default), longterm (VOT Pr/Re/F from the confidences), lasher, rgbt234",
    )  # fmt: skip
    parser.add_argument("--convention", default="pytracking", choices=CONVENTIONS, help="OPE metric convention")
    parser.add_argument(
        "--resolution", type=int, default=100, help="longterm: number of confidence thresholds (default 100)"
    )
    parser.add_argument(
        "--first-frame", default="keep", choices=("keep", "vot"),
        help="longterm: score frame 0 as written (keep) or as the VOT toolkit stores it, a miss (vot)",
    )  # fmt: skip
    parser.add_argument("--exclude-invalid-frames", action="store_true", help="pytracking: leave invalid frames out")
    parser.add_argument("--skip-missing", action="store_true", help="score only sequences every result set has")
    parser.add_argument(
        "--pad-results", action="store_true",
        help="results without a record may differ in length: pad with zero boxes or cut (pytracking's rule)",
    )  # fmt: skip
    parser.add_argument(
        "--force", action="store_true",
        help="score results whose record says they were made on another benchmark (other lengths, first boxes, "
        "dataset kind, split or second sensor) or whose files changed after the run",
    )  # fmt: skip
    parser.add_argument("--per-sequence", action="store_true", help="also print every sequence's scores")


def run(args: argparse.Namespace) -> int:
    from .report import attribute_table, sequence_table, summary_table, write_report

    names = [name for name, _ in args.results]
    if len(set(names)) != len(names):
        usage_error(f"result set names must differ, got {names}; write NAME=DIR to name them")
    metric = getattr(args, "metric", "ope")
    if metric != "ope" and args.exclude_invalid_frames:
        usage_error("--exclude-invalid-frames is for --metric ope; the other metrics have their own absent-frame rules")
    dataset = load_dataset_from_args(args)
    if metric != "ope":
        return _run_metric(args, metric, dataset)
    from .results import evaluate

    evaluation = evaluate(
        dataset,
        dict(args.results),
        convention=args.convention,
        exclude_invalid_frames=args.exclude_invalid_frames,
        skip_missing=args.skip_missing,
        dataset_name=dataset.name,
        force=args.force,
        pad=args.pad_results,
    )
    return _report(args, evaluation, (summary_table, attribute_table), sequence_table, write_report)


def _report(
    args: argparse.Namespace,
    evaluation: Any,
    tables: Sequence[Callable[[Any], Table]],
    sequence_table: Callable[[Any], Table],
    write: Callable[[Any, Path], dict[str, Path]],
) -> int:
    """Print what was left out or let through, the ``tables`` (and ``sequence_table`` with --per-sequence), and
    ``write`` the report to --out; shared by every --metric."""
    _print_adjustments(evaluation)
    for table in tables:
        print()
        print(table(evaluation).to_text())
    if args.per_sequence:
        print()
        print(sequence_table(evaluation).to_text())
    if args.out:
        paths = write(evaluation, args.out)
        print(f"\nwrote {len(paths)} files to {args.out}: {', '.join(sorted(p.name for p in paths.values()))}")
    return 0


def _print_adjustments(evaluation: Evaluation | MetricEvaluation) -> None:
    for name, missing in evaluation.missing.items():
        print(f"{name}: no results for {len(missing)} sequence(s), left out for all: {', '.join(missing)}")
    for name, notes in evaluation.notes.items():
        for note in notes:
            print(f"{name}: note: {note}")
    for name, notes in evaluation.adjusted.items():
        print(f"{name}: {len(notes)} sequence(s) do not fit the benchmark and were scored as asked:")
        for note in notes:
            print(f"  {note}")


def _run_metric(args: argparse.Namespace, metric: str, dataset: Dataset) -> int:
    """``--metric longterm | lasher | rgbt234``: score, print the tables, write the report."""
    from .report import metric_sequence_table, metric_summary_table, write_metric_report
    from .results import evaluate_longterm, evaluate_rgbt

    common = {
        "skip_missing": args.skip_missing,
        "dataset_name": dataset.name,
        "force": args.force,
        "pad": args.pad_results,
    }
    if metric == "longterm":
        if args.resolution < 4:
            usage_error(f"--resolution must be at least 4 (+inf, -inf and two more thresholds), got {args.resolution}")
        evaluation = evaluate_longterm(
            dataset, dict(args.results), resolution=args.resolution, first_frame=args.first_frame, **common
        )
    else:
        evaluation = evaluate_rgbt(dataset, dict(args.results), convention=metric, **common)
    return _report(args, evaluation, (metric_summary_table,), metric_sequence_table, write_metric_report)
