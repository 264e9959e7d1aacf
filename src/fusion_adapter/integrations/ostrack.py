"""OSTrack (botaoye/OSTrack): put a saved adapter into the ``OSTrack`` network of a user's checkout.

    # lib/test/tracker/ostrack_fused.py in an OSTrack checkout
    from lib.test.tracker.ostrack import OSTrack
    from fusion_adapter.integrations import ostrack as fa_ostrack

    class OSTrackFused(OSTrack):
        def __init__(self, params, dataset_name):
            super().__init__(params, dataset_name)   # builds and loads OSTrack_ep0300.pth.tar as it always does
            self.network = fa_ostrack.fused(self.network, "/abs/path/runs/ostrack256-trans2seg/adapter")

    def get_tracker_class():
        return OSTrackFused

OSTrack's tracker then runs unchanged: ``self.network.forward(template=..., search=..., ce_template_mask=...)``
reaches the network through the fused model, whose hooks fuse the backbone's search tokens with the side branch's
features of the search crop, and ``self.network.box_head.cal_bbox`` falls through to the head. OSTrack's module
names are those of the ``ostrack*`` bindings (``backbone`` takes ``z=`` and ``x=``, ``box_head``), so the binding
the adapter was trained for gives the hook points, on OSTrack's own class.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from torch import nn

from ..errors import FusionAdapterError
from . import fused_for_tracking

if TYPE_CHECKING:
    from ..attach import FusedModel

__all__ = ["fused"]


def fused(
    network: nn.Module,
    adapter: str | os.PathLike,
    *,
    side: nn.Module | list[nn.Module] | None = None,
    verify: bool = True,
) -> FusedModel:
    """The adapter saved in ``adapter`` (a directory from ``fa.save_adapter`` or ``fusion-adapter train``) fused into
    ``network``, an ``OSTrack`` module of OSTrack's code base (or one with its layout), in eval mode on its device.

    Loading goes through ``fa.load_fused(adapter, net=network)``: the tracker binding adapter.json records gives
    the hook points, the side branch is rebuilt from its record (``side=`` gives it instead), and with ``verify``
    the network's weights must be the ones the adapter was trained with. Use the returned model where the
    network was (``tracker.network = fused(tracker.network, ...)``); ``with model.disabled():`` tracks with the
    plain network, bit for bit, and ``model.detach()`` gives it back untouched.
    """
    if not isinstance(network, nn.Module) or not all(hasattr(network, n) for n in ("backbone", "box_head")):
        raise FusionAdapterError(
            f"fused() takes OSTrack's network (a module with .backbone and .box_head, the tracker's self.network), "
            f"got {type(network).__name__}"
        )
    reference = next(network.parameters(), None)
    device = None if reference is None else str(reference.device)
    model = fused_for_tracking(adapter, net=network, side=side, verify=verify, device=device)
    if model.aux_channels:
        model.detach()
        raise FusionAdapterError(
            f"the adapter's side branches read {model.aux_channels} aux channel(s) of a second sensor, which OSTrack's "
            "own tracker never crops (it reads RGB frames); track stacked frames with the library's tracker: "
            "fa.load_fused(adapter, ...).online_tracker()"
        )
    return model
