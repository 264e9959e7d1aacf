"""Put a fusion adapter into your own pretrained pytracking ToMP in a few lines, and take it out again.

Builds the network (``tomp50`` from the pytracking checkpoint given on the command line, otherwise
the bundled ``tomp_tiny`` so that it runs without files), a side branch and a ``FeatureFusionAdapter``
sized from the binding and the side branch's ``feature_info``; attaches it with hooks, shows that
``disabled()`` gives the original head features bit for bit, saves an adapter-only checkpoint, loads
the fused tracker back from it and detaches. Run:

    python examples/attach_pytracking_tomp.py                              # bundled tomp_tiny
    python examples/attach_pytracking_tomp.py --checkpoint ToMP50.pth.tar  # your pytracking ToMP-50
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

import fusion_adapter as fa
from fusion_adapter.side import side_dims


@dataclass(frozen=True)
class AttachReport:
    """What the example checked, for a reader (printed) and for a test (returned)."""

    adapter_dir: Path
    disabled_is_original: bool
    fusion_changes_features: bool
    reloaded_matches_saved: bool
    detached_is_original: bool


def head_features(net: nn.Module, images: torch.Tensor) -> torch.Tensor:
    """The features ToMP's head computes from tracker crops: what the adapter replaces."""
    backbone = net.extract_backbone_features(images)
    return net.head.extract_head_feat(net.get_backbone_head_feat(backbone))


def main(
    checkpoint: Path | None = None,
    out_dir: Path = Path("runs/attach-example"),
    side_checkpoint: Path | None = None,
) -> AttachReport:
    """Attach, compare with the untouched network, save, reload and detach; returns what was checked."""
    if checkpoint is not None:
        tracker_name, side_name = "tomp50", "trans2seg"
        net = fa.trackers.create(tracker_name, checkpoint=str(checkpoint))
        side_options = {"checkpoint": str(side_checkpoint)} if side_checkpoint is not None else {}
    else:
        tracker_name, side_name = "tomp_tiny", "trans2seg_tiny"
        net = fa.trackers.create(tracker_name, pretrained=True)
        side_options = {"pretrained": True}
    side = fa.side_branches.create(side_name, **side_options)
    binding = fa.trackers.get(tracker_name)

    adapter = fa.FeatureFusionAdapter(main_dim=binding.feature_dim, side_dims=side_dims(side))
    size = binding.crop.crop_size
    images = torch.randn(2, 3, size, size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        original = head_features(net, images)

        fused = fa.attach(net, adapter, side, tracker=tracker_name).eval()
        fused.print_trainable_parameters()
        fused_features = head_features(fused, images)
        with fused.disabled():
            disabled = head_features(fused, images)

        # the side branch records how fa.side_branches.create built it, so load_fused rebuilds the same one
        adapter_dir = fa.save_adapter(out_dir / f"{tracker_name}-{side_name}", adapter, tracker=tracker_name, side=side)
        fused.detach()
        reloaded = fa.load_fused(adapter_dir, net=net).eval()   # side branch rebuilt from adapter.json
        reloaded_features = head_features(reloaded, images)
        reloaded.detach()
        detached = head_features(net, images)

    report = AttachReport(
        adapter_dir=adapter_dir,
        disabled_is_original=torch.equal(disabled, original),
        fusion_changes_features=not torch.equal(fused_features, original),
        reloaded_matches_saved=torch.equal(reloaded_features, fused_features),
        detached_is_original=torch.equal(detached, original),
    )
    print(f"adapter checkpoint: {sorted(p.name for p in adapter_dir.iterdir())} in {adapter_dir}")
    print(f"disabled() == original network, bit for bit: {report.disabled_is_original}")
    print(f"fused features differ from the original:    {report.fusion_changes_features}")
    print(f"load_fused reproduces the saved adapter:     {report.reloaded_matches_saved}")
    print(f"after detach() == original network:          {report.detached_is_original}")
    return report


def existing_file(text: str) -> Path:
    """argparse type: a path that must name an existing file."""
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text!r} is not an existing file")
    return path


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options of the example."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=existing_file, help="pytracking ToMP-50 .pth.tar (default: tomp_tiny)")
    parser.add_argument("--side-checkpoint", type=existing_file, help="Trans2Seg weights of the side branch (tomp50)")
    parser.add_argument(
        "--out", type=Path, default=Path("runs/attach-example"),
        help="where the adapter checkpoint goes (default: runs/attach-example)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.side_checkpoint is not None and args.checkpoint is None:
        parser.error("--side-checkpoint goes with --checkpoint (tomp_tiny uses the bundled trans2seg_tiny)")
    return args


if __name__ == "__main__":
    arguments = parse_args()
    main(arguments.checkpoint, arguments.out, arguments.side_checkpoint)
