"""Shared fixtures for the test suite."""

from __future__ import annotations

import pytest
import torch

from tests.helpers import SYNTHETIC_CLASSES
from tests.tiny_models import TinySide, TinyTracker, tiny_adapter

# Test models are tiny: intra-op threads only add synchronisation (and thrash on a busy machine).
torch.set_num_threads(1)


@pytest.fixture
def tiny_parts():
    torch.manual_seed(0)
    return TinyTracker(), tiny_adapter(), TinySide()


@pytest.fixture
def images():
    torch.manual_seed(1)
    return torch.rand(3, 3, 32, 32)


@pytest.fixture(scope="session")
def synthetic_tiny(tmp_path_factory):
    """The 'tiny' synthetic TOTB-format benchmark (SYNTHETIC_CLASSES), rendered once per test session.

    Tests take what they need with splits: 'totem-train' (Beaker, GlassBall, WubbleBubble), 'classes:Opaque*', ...
    """
    from fusion_adapter.data.synthetic import render_benchmark

    root = tmp_path_factory.mktemp("synthetic-tiny")
    render_benchmark(root, preset="tiny", seed=0, classes=list(SYNTHETIC_CLASSES), progress=False)
    return root
