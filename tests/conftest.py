"""Shared fixtures for the test suite."""

from __future__ import annotations

import pytest
import torch

from tests.tiny_models import TinySide, TinyTracker, tiny_adapter

torch.set_num_threads(2)


@pytest.fixture
def tiny_parts():
    torch.manual_seed(0)
    return TinyTracker(), tiny_adapter(), TinySide()


@pytest.fixture
def images():
    torch.manual_seed(1)
    return torch.rand(3, 3, 32, 32)
