"""``fusion-adapter track``: run a plain or fused tracker over a benchmark and write its results."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from .. import options, threads
from .. import precision as precisions
from ..errors import FusionAdapterError
from .cli import add_dataset_arguments, load_dataset_from_args

#: What each tracked sequence leaves in the results folder (``runner``'s names): boxes, times, scores, record.
_RESULT_SUFFIXES = (".txt", "_time.txt", "_confidence.txt", "_record.json")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataset_arguments(parser)
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--tracker", help="registered tracker binding to run as it is (see fusion-adapter list)")
    which.add_argument("--adapter", type=Path, help="adapter directory: runs its recorded tracker fused with it")
    options.add_weights(parser)
    parser.add_argument("--out", required=True, type=Path, help="results folder (<sequence>.txt, <sequence>_time.txt)")
    options.add_resume(parser, "track", discarded="its result files")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (sequences are sharded)")
    threads.add_argument(parser, "the cores shared out over the workers, at least 1", per_worker=True)
    precisions.add_arguments(parser)
    options.add_quiet(parser)
    options.add_allow_sensor_mismatch(parser, "track")


def eval_command(args: argparse.Namespace) -> str:
    """The ``fusion-adapter eval`` command that scores what this ``track`` run wrote, on the same benchmark."""
    parts = ["fusion-adapter", "eval", "--dataset-root", str(args.dataset_root)]
    if args.dataset != "totb":
        parts += ["--dataset", args.dataset]
    for option in ("split", "subset", "depth_form", "infrared_form"):
        value = getattr(args, option, None)
        if value:
            parts += [f"--{option.replace('_', '-')}", value]
    return shlex.join([*parts, "--results", str(args.out)])


def tracked_sequences(out: Path) -> list[str]:
    """The sequences a results folder holds results of (their boxes or records), sorted."""
    if not out.is_dir():
        return []
    names = set()
    for path in out.iterdir():
        if path.name.endswith("_record.json"):
            names.add(path.name[: -len("_record.json")])
        elif path.suffix == ".txt" and not path.name.endswith(("_time.txt", "_confidence.txt")):
            names.add(path.stem)
    return sorted(names)


def check_out_folder(out: Path, resume: bool, restart: bool) -> None:
    """The one rule for a used output folder: refused unless ``--resume`` (finished sequences are kept when their
    records match this run) or ``--restart`` (their result files are deleted and every sequence tracked again)."""
    found = tracked_sequences(out)
    if not found or resume:
        return
    if restart:
        for name in found:
            for suffix in _RESULT_SUFFIXES:
                (out / f"{name}{suffix}").unlink(missing_ok=True)
        print(f"--restart: deleted the results of {len(found)} sequence(s) in {out}")
        return
    shown = ", ".join(found[:3]) + (f" and {len(found) - 3} more" if len(found) > 3 else "")
    raise FusionAdapterError(
        f"{out} already holds the results of {len(found)} sequence(s) ({shown}); pass --resume to keep the finished "
        "ones and track the rest (their records must match this run), --restart to track every sequence again "
        "(their files are deleted), or choose another --out"
    )


def run(args: argparse.Namespace) -> int:
    import fusion_adapter as fa

    from .runner import run_tracker

    network_kwargs = options.weights_kwargs(args)
    if args.tracker is not None:
        fa.trackers.get(args.tracker)  # an unknown name fails before any data is read
    check_out_folder(args.out, args.resume, args.restart)
    fused = None
    if args.adapter is not None:
        fused = fa.load_fused(
            args.adapter, precision=args.precision, autocast_tracker=args.autocast_tracker, **network_kwargs
        )
    dataset = load_dataset_from_args(args, sensor=None if fused is None else fused.sensor)  # the adapter's preparation
    provenance: dict[str, object] = {
        "checkpoint": None if args.checkpoint is None else str(args.checkpoint.resolve()),
        "pretrained": args.pretrained,
    }
    if fused is not None:
        tracker = fused.online_tracker()  # it carries its provenance: tracker, adapter identity, precision
        if args.allow_sensor_mismatch:
            tracker.sensor = None  # the modality and preparation checks off; the channel count still holds
        name = f"{fused.tracker_name} + {args.adapter}"
        precision = fused.precision
        whole = fused.autocast_tracker and precision.reduced
        scope = "the whole fused tracker" if whole else "the adapter and side branch"
    else:
        tracker = fa.trackers.create_tracker(args.tracker, **network_kwargs)
        name = args.tracker
        precision, scope = precisions.resolve(args.precision or "fp32", _device(tracker)), "the tracker"
        if args.autocast_tracker and precision.reduced:
            tracker = precisions.AutocastTracker(tracker, precision)
        elif precision.reduced:  # no adapter or side branch to put in low precision
            print(f"note: a plain tracker has no adapter or side branch, so --precision {args.precision} changes "
                  "nothing without --autocast-tracker; tracking in fp32")
            precision = precisions.Precision("fp32", precision.device_type, args.precision, "no adapter to run in it")
        provenance.update(precisions.record(precision, args.autocast_tracker))
    if not args.quiet:
        print(f"precision: {precision.describe()} for {scope}")
    summary = run_tracker(
        tracker, dataset, args.out, workers=args.workers, on_error=args.on_error, progress=not args.quiet,
        provenance=provenance, threads=args.threads,
    )  # fmt: skip
    print(f"{name}: {summary}")
    print(f"results in {args.out}; score them with: {eval_command(args)}")
    return 0


def _device(tracker: object) -> str:
    """The device of an online tracker's network (CPU when it cannot be told)."""
    import torch

    net = getattr(tracker, "net", None)
    reference = next(net.parameters(), None) if isinstance(net, torch.nn.Module) else None
    return "cpu" if reference is None else str(reference.device)
