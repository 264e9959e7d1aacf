"""``fusion-adapter vot``: a TraX tracker for the VOT toolkit, serving a fused tracker's rectangles and confidence.

trackers.ini of a VOT workspace::

    [tomp50_trans2seg_seed1]
    label = ToMP-50 + adapter
    protocol = trax
    command = fusion-adapter vot --adapter runs/tomp50-trans2seg/adapter --checkpoint ToMP50.pth.tar

The command speaks TraX on stdin/stdout (or TRAX_SOCKET), so it prints nothing there: messages go to
stderr, and file descriptor 1 is pointed at stderr once the protocol stream is set aside.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .. import options, threads
from .. import precision as precisions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--adapter", required=True, type=Path, help="adapter directory (from fa.save_adapter / train)")
    options.add_weights(parser)
    parser.add_argument(
        "--channels",
        default="color",
        help="comma-separated TraX channels to read: color, plus depth or ir for an adapter whose side branch reads "
        "a second sensor (default color)",
    )
    options.add_depth_form(parser, "with --channels color,depth, the depth frames")
    options.add_infrared_form(parser, "with --channels color,ir, the infrared frames")
    options.add_allow_sensor_mismatch(parser, "serve")
    options.add_device(parser, default=None, default_help="cpu")
    threads.add_argument(parser)
    precisions.add_arguments(parser)
    parser.add_argument("--name", default=None, help="tracker name announced to the client (default: tracker, run folder, adapter identity prefix)")


def run(args: argparse.Namespace) -> int:
    from ..cli import usage_error
    from ..data.multimodal import DepthPreprocessing, ThermalPreprocessing
    from ..errors import FusionAdapterError
    from ..sensor import preparation
    from . import adapter_result_name, fused_for_tracking
    from .vot import check_channels, check_tracker_channels, protect_protocol_stream, serve

    try:
        channels = check_channels(args.channels.split(","))
    except FusionAdapterError as exc:
        usage_error(str(exc))
    for option, channel in (("depth_form", "depth"), ("infrared_form", "ir")):
        if getattr(args, option) is not None and channel not in channels:
            usage_error(f"--{option.replace('_', '-')} prepares the {channel} channel; pass --channels color,{channel}")
    protect_protocol_stream()  # before anything can print: the protocol owns stdout from here on
    threads.apply(args)
    network_kwargs = options.weights_kwargs(args)
    fused = fused_for_tracking(
        args.adapter, device=args.device, precision=args.precision, autocast_tracker=args.autocast_tracker,
        **network_kwargs,
    )
    tracker = fused.online_tracker()
    if "depth" in channels:  # the adapter's recorded preparation, the form option in place of its form
        aux = DepthPreprocessing(**preparation(fused.sensor, "depth", args.depth_form))
    elif "ir" in channels:
        aux = ThermalPreprocessing(**preparation(fused.sensor, "thermal", args.infrared_form))
    else:
        aux = None
    if args.allow_sensor_mismatch:
        tracker.sensor = None
    try:
        check_tracker_channels(tracker, channels, aux)
    except FusionAdapterError as exc:
        usage_error(str(exc))
    name = args.name or adapter_result_name(fused.tracker_name, args.adapter)

    def log(message: str) -> None:
        print(f"fusion-adapter vot: {message}", file=sys.stderr, flush=True)

    frames = serve(
        tracker,
        channels=channels,
        aux=aux,
        name=name,
        description=f"{fused.tracker_name} fused with the adapter in {args.adapter.resolve()}",
        metadata={"adapter": str(args.adapter.resolve())},
        log=log,
    )
    log(f"done: {frames} frame(s) tracked")
    return 0
