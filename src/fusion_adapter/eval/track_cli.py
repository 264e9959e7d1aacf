"""``fusion-adapter track``: run a plain or fused tracker over a benchmark and write its results."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .cli import add_dataset_arguments, load_dataset_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataset_arguments(parser)
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--tracker", help="registered tracker binding to run as it is (see fusion-adapter list)")
    which.add_argument("--adapter", type=Path, help="adapter directory: runs its recorded tracker fused with it")
    weights = parser.add_mutually_exclusive_group()
    weights.add_argument("--checkpoint", type=Path, help="tracker network weights (pytracking .pth.tar or safetensors)")
    weights.add_argument("--pretrained", action="store_true", help="use the weights bundled with the package")
    parser.add_argument("--out", required=True, type=Path, help="results folder (<sequence>.txt, <sequence>_time.txt)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (sequences are sharded)")


def _adapter_sha256(directory: Path) -> str | None:
    """The weights checksum adapter.json records (load_fused has checked the weights against it)."""
    from ..checkpoint import CONFIG_FILE

    try:
        return json.loads((directory / CONFIG_FILE).read_text()).get("weights_sha256")
    except (OSError, ValueError, AttributeError):
        return None


def run(args: argparse.Namespace) -> int:
    import fusion_adapter as fa

    from .runner import run_tracker

    network_kwargs: dict[str, object] = {}
    if args.checkpoint is not None:
        network_kwargs["checkpoint"] = args.checkpoint
    if args.pretrained:
        network_kwargs["pretrained"] = True
    if args.tracker is not None:
        fa.trackers.get(args.tracker)  # an unknown name fails before any data is read
    dataset = load_dataset_from_args(args)
    provenance: dict[str, object] = {
        "checkpoint": None if args.checkpoint is None else str(args.checkpoint.resolve()),
        "pretrained": bool(args.pretrained),
        "precision": "float32",
    }
    if args.adapter is not None:
        fused = fa.load_fused(args.adapter, **network_kwargs)
        tracker = fused.online_tracker()
        name = f"{fused.tracker_name} + {args.adapter}"
        provenance["tracker"] = fused.tracker_name
        provenance["adapter"] = str(args.adapter.resolve())
        provenance["adapter_sha256"] = _adapter_sha256(args.adapter)
    else:
        tracker = fa.trackers.create_tracker(args.tracker, **network_kwargs)
        name = args.tracker
        provenance["tracker"] = args.tracker
    summary = run_tracker(
        tracker, dataset, args.out, workers=args.workers, on_error=args.on_error, provenance=provenance
    )
    print(f"{name}: {summary}")
    print(f"results in {args.out}; score them with: fusion-adapter eval --dataset-root {args.dataset_root} "
          f"--results {args.out}")
    return 0
