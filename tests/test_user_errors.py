"""User mistakes that used to raise a bare TypeError are fa.FusionAdapterError subclasses, and still TypeErrors.

Regression of issue 26 (item 5): the user guide says every error a user's input causes is an
``fa.FusionAdapterError``, but a float frame and a ``torch.compile``'d network raised plain ``TypeError``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.errors import OptionError


def test_a_float_frame_is_a_named_error_and_still_a_type_error():
    tracker = fa.trackers.create_tracker("tomp_tiny", pretrained=True)
    frame = np.random.default_rng(0).random((72, 96, 3), dtype=np.float32)
    for caught in (fa.FusionAdapterError, TypeError):
        with pytest.raises(caught, match=r"frames must be uint8 .*\(x \* 255\)\.astype\(np\.uint8\)"):
            tracker.initialize(frame, (10, 10, 20, 20))
    with pytest.raises(OptionError, match="frames must be numpy arrays"):
        tracker.initialize(torch.zeros(72, 96, 3, dtype=torch.uint8), (10, 10, 20, 20))


def test_a_compiled_network_is_a_named_error_and_still_a_type_error():
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    adapter = fa.FeatureFusionAdapter.for_tracker("tomp_tiny", side)
    compiled = torch.compile(net)  # wrapping only: nothing is compiled before the first call
    for caught in (fa.FusionAdapterError, TypeError):
        with pytest.raises(caught, match="torch.compile'd module: attach the adapter first, then compile"):
            fa.attach(compiled, adapter, side, tracker="tomp_tiny")
    with pytest.raises(OptionError, match="adapter must be a fa.FeatureFusionAdapter"):
        fa.attach(net, object(), side, tracker="tomp_tiny")


def test_create_tracker_builds_the_network_and_its_tracker_with_their_own_options():
    """One call for a frozen tracker: network options as keywords, the tracker's parameters in params=."""
    tracker = fa.trackers.create_tracker("tomp_tiny", pretrained=True, params={"sample_memory_size": 3})
    assert tracker.params.sample_memory_size == 3 and tracker.provenance["tracker"] == "tomp_tiny"
    assert tracker.provenance["adapter"] is None
    with pytest.raises(OptionError, match=r"sample_memory_size.*parameters go in params=\{\.\.\.\}"):
        fa.trackers.create_tracker("tomp_tiny", pretrained=True, sample_memory_size=3)
    with pytest.raises(OptionError, match="unknown ToMP tracker parameter.*'sample_memory'"):
        fa.trackers.create_tracker("tomp_tiny", pretrained=True, params={"sample_memory": 3})
