"""Bundled weights: missing ones fail with a clear message naming what is shipped."""

from __future__ import annotations

import pytest

from fusion_adapter.weights import WEIGHTS_DIR, bundled_weights


def test_missing_bundled_weights_name_the_file_and_the_alternatives():
    with pytest.raises(FileNotFoundError, match="no bundled weights for 'nonexistent'.*checkpoint=PATH"):
        bundled_weights("nonexistent")


def test_bundled_weights_resolve_inside_the_package():
    for path in WEIGHTS_DIR.glob("*.safetensors"):
        assert bundled_weights(path.stem) == path
