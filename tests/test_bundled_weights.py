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


@pytest.mark.parametrize("name", ["tomp_tiny", "dimp_tiny", "atom_tiny", "ostrack_tiny"])
def test_bundled_tracker_weights_load_with_pretrained_and_record_how_they_were_made(name):
    import json

    import torch
    from safetensors.torch import load_file

    import fusion_adapter as fa

    weights = bundled_weights(name)
    net = fa.trackers.create(name, pretrained=True)
    saved = load_file(str(weights))
    assert all(torch.equal(net.state_dict()[k], v) for k, v in saved.items()) and not net.training
    sidecar = json.loads(weights.with_suffix(".json").read_text())
    assert sidecar["tracker"] == name and sidecar["epochs"] >= 1 and sidecar["pretrain_config"]["seed"] == 0
    assert weights.stat().st_size < 8 * 2**20  # a few MB at most


def test_the_first_release_of_tomp_tiny_stays_loadable_beside_the_current_one():
    """tomp_tiny was replaced by a stronger release; adapters trained on the first one still need its weights."""
    import json

    import torch
    from safetensors.torch import load_file

    import fusion_adapter as fa
    from fusion_adapter.weights import earlier_releases

    assert "r1" in earlier_releases()
    first = fa.trackers.create("tomp_tiny", pretrained="r1")
    saved = load_file(str(bundled_weights("tomp_tiny", "r1")))
    assert all(torch.equal(first.state_dict()[k], v) for k, v in saved.items())
    current = fa.trackers.create("tomp_tiny", pretrained=True).state_dict()
    key = "feature_extractor.conv1.weight"
    assert not torch.equal(current[key], first.state_dict()[key])
    sidecars = [json.loads(bundled_weights("tomp_tiny", r).with_suffix(".json").read_text()) for r in ("r1", None)]
    assert [s["epochs"] for s in sidecars] == [10, 30]
