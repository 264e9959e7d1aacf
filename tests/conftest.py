"""Shared fixtures for the test suite."""

from __future__ import annotations

import pytest
import torch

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
    """The 'tiny' synthetic TOTB-format benchmark, rendered once per test session (a few seconds)."""
    from fusion_adapter.data.synthetic import render_benchmark

    root = tmp_path_factory.mktemp("synthetic-tiny")
    render_benchmark(root, preset="tiny", seed=0, classes=["Beaker", "GlassBall", "OpaqueBall"], progress=False)
    return root
