"""Property-based tests of damaged files: whatever is done to adapter.json or to a recipe, the result is a clear
:class:`fa.FusionAdapterError` (or a file that still loads), never a traceback of another kind.

Issue 25, item 9: format_version "1.0" or null, a missing ``adapter`` key or a JSON list gave ValueError, TypeError,
KeyError or AttributeError tracebacks in track, export and vot; a typo in a recipe's ``[side]`` / ``[tracker]``
options gave the builder's TypeError.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import pytest
import tomllib
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fusion_adapter as fa
from fusion_adapter.checkpoint import CONFIG_FILE
from fusion_adapter.train import RecipeError, build_fused, recipe_from_dict, recipe_path
from tests.tiny_models import TINY_SPEC, TinySide, TinyTracker, tiny_adapter

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

#: JSON values a damaged or hand-edited file may hold where something else was.
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 10**6) | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=6,
)


def _paths(value, prefix=()):
    """Every path (tuple of keys and indexes) into a JSON document, the document itself included."""
    yield prefix
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _paths(item, (*prefix, key))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from _paths(item, (*prefix, index))


def _mutated(document, path, mode, value):
    """``document`` with the entry at ``path`` replaced by ``value`` or deleted (``mode``), a deep copy."""
    result = copy.deepcopy(document)
    if not path:
        return value
    target = result
    for key in path[:-1]:
        target = target[key]
    if mode == "delete":
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return result


@pytest.fixture(scope="module")
def saved_folder(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    net, side = TinyTracker().eval(), TinySide()
    folder = tmp_path_factory.mktemp("adapter") / "saved"
    fa.attach(net, tiny_adapter(), side, spec=TINY_SPEC, modules_to_save=["head.classifier"]).save(folder, epochs=1)
    return folder


@SETTINGS
@given(data=st.data())
def test_any_edit_to_adapter_json_is_a_clear_error_or_still_loads(saved_folder, tmp_path_factory, data):
    folder = tmp_path_factory.mktemp("edited") / "adapter"
    shutil.copytree(saved_folder, folder)
    document = json.loads((saved_folder / CONFIG_FILE).read_text())
    path = data.draw(st.sampled_from(list(_paths(document))), label="path")
    mode = data.draw(st.sampled_from(["replace", "delete"] if path else ["replace"]), label="mode")
    value = data.draw(json_values, label="value")
    edited = _mutated(document, path, mode, value)
    (folder / CONFIG_FILE).write_text(json.dumps(edited))
    try:
        fused = fa.load_fused(folder, net=TinyTracker().eval(), side=TinySide())
    except fa.FusionAdapterError:
        return
    fused.detach()
    assert path[:1] in ((), ("training",), ("library_version",)) or edited == document  # only notes may change


@SETTINGS
@given(data=st.data())
def test_any_unknown_or_mistyped_recipe_key_is_a_recipe_error(tmp_path_factory, data):
    document = tomllib.loads(recipe_path("tomp_tiny-synthetic").read_text())
    paths = [p for p in _paths(document) if p and not (p[-1] == "name" and len(p) == 1)]
    path = data.draw(st.sampled_from(paths), label="path")
    mode = data.draw(st.sampled_from(["replace", "rename"]), label="mode")
    if mode == "rename" and isinstance(path[-1], str):
        renamed = data.draw(st.text(min_size=1, max_size=8), label="new name")
        edited = copy.deepcopy(document)
        target = edited
        for key in path[:-1]:
            target = target[key]
        target[renamed] = target.pop(path[-1])
    else:
        edited = _mutated(document, path, "replace", data.draw(json_values, label="value"))
    root = tmp_path_factory.mktemp("data")
    try:
        recipe = recipe_from_dict(edited, {"synthetic": str(root), "tracker-pretraining": str(root)})
    except RecipeError:
        return
    if path[0] in ("tracker", "side"):  # the builders see their options only when they are called
        try:
            build_fused(recipe).detach()
        except fa.FusionAdapterError:
            return
