"""pytracking .pth.tar files load weights-only, without pytracking, with strict key/shape checks."""

from __future__ import annotations

import pickle
import sys

import pytest
import torch
from torch import nn

import fusion_adapter as fa
from fusion_adapter.trackers.pytracking_checkpoint import (
    CheckpointError,
    InertObject,
    load_pytracking_checkpoint,
    load_pytracking_state_dict,
    load_state_dict_strict,
)
from tests.helpers import save_pytracking_checkpoint


def _save_with_foreign_objects(path, state_dict, legacy: bool = False) -> None:
    save_pytracking_checkpoint(
        path, state_dict, "ToMPnet", ("tompnet50", "ltr.models.tracking.tompnet", {"head_layer": "layer3"}), legacy
    )


@pytest.fixture(scope="module")
def tiny_state():
    torch.manual_seed(0)
    return fa.trackers.create("tomp_tiny").state_dict()


@pytest.mark.parametrize("legacy", [False, True])
def test_foreign_objects_load_without_pytracking(tmp_path, tiny_state, legacy):
    path = tmp_path / "tomp_tiny.pth.tar"
    _save_with_foreign_objects(path, tiny_state, legacy=legacy)
    assert "ltr" not in sys.modules
    with pytest.raises(pickle.UnpicklingError):  # plain weights-only loading refuses the foreign classes
        torch.load(path, weights_only=True)
    checkpoint = load_pytracking_checkpoint(path)
    assert "ltr" not in sys.modules  # nothing foreign was imported
    constructor = checkpoint["constructor"]
    assert isinstance(constructor, InertObject)
    assert type(constructor).__module__ == "ltr.admin.model_constructor"
    assert type(constructor).__qualname__ == "NetConstructor"
    assert constructor.state["fun_name"] == "tompnet50"
    weights = load_pytracking_state_dict(path)
    assert set(weights) == set(tiny_state)
    net = fa.trackers.create("tomp_tiny", checkpoint=path)
    for key, value in net.state_dict().items():
        assert torch.equal(value, tiny_state[key]), key


def test_bare_state_dict_and_safetensors(tmp_path, tiny_state):
    from safetensors.torch import save_file

    torch.save(tiny_state, tmp_path / "plain.pth")
    assert set(load_pytracking_state_dict(tmp_path / "plain.pth")) == set(tiny_state)
    unique = {k: v.clone().contiguous() for k, v in tiny_state.items() if "query_embed_fg_decoder" not in k}
    unique["head.filter_predictor.query_embed_fg_decoder.weight"] = unique["head.filter_predictor.query_embed_fg.weight"].clone()
    save_file(unique, tmp_path / "w.safetensors")
    net = fa.trackers.create("tomp_tiny", checkpoint=tmp_path / "w.safetensors")
    assert torch.equal(net.head.classifier.linear.weight, tiny_state["head.classifier.linear.weight"])


def test_wrong_shapes_and_missing_keys_are_listed(tmp_path, tiny_state):
    broken = dict(tiny_state)
    del broken["head.classifier.linear.bias"]
    broken["head.bb_regressor.bbreg_layer.weight"] = torch.zeros(4, 3, 3, 3)
    broken["head.extra.weight"] = torch.zeros(1)
    path = tmp_path / "broken.pth.tar"
    _save_with_foreign_objects(path, broken)
    with pytest.raises(CheckpointError) as info:
        fa.trackers.create("tomp_tiny", checkpoint=path)
    message = str(info.value)
    assert "missing keys (1)" in message and "head.classifier.linear.bias" in message
    assert "unexpected keys (1)" in message and "head.extra.weight" in message
    assert "shape mismatches (1)" in message
    assert "head.bb_regressor.bbreg_layer.weight: checkpoint (4, 3, 3, 3), network (4, 64, 3, 3)" in message


def test_long_listings_are_truncated():
    with pytest.raises(CheckpointError, match=r"missing keys \(40\)[\s\S]*and 15 more"):
        load_state_dict_strict(nn.Sequential(*[nn.Linear(1, 1) for _ in range(20)]), {})


def test_no_net_entry_and_missing_file(tmp_path):
    torch.save({"epoch": 1, "settings": "x"}, tmp_path / "odd.pth.tar")
    with pytest.raises(CheckpointError, match="no 'net' entry"):
        load_pytracking_state_dict(tmp_path / "odd.pth.tar")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_pytracking_state_dict(tmp_path / "absent.pth.tar")
    (tmp_path / "junk.pth.tar").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        load_pytracking_state_dict(tmp_path / "junk.pth.tar")
