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


# --- results and confidence files -------------------------------------------------------------------------------


class _ShiftTracker:
    """Moves the first box one pixel right per frame; scores fall off frame by frame."""

    def initialize(self, image, box):
        self.box, self.frame = list(box), 0

    def track(self, image):
        self.frame += 1
        return [self.box[0] + self.frame, *self.box[1:]], 1.0 / (1 + self.frame)


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    """A two-sequence TOTB root and the results (boxes, times, confidences, records) of a run on it."""
    from tests.helpers import make_totb

    root = make_totb(tmp_path_factory.mktemp("totb"), classes=("Beaker",), per_class=2, n=5)
    results = tmp_path_factory.mktemp("results") / "shift"
    fa.eval.run_tracker(_ShiftTracker(), fa.data.load_totb(root), results, progress=False)
    return root, results


def _damage(text: bytes, how: str, at: float, junk: bytes) -> bytes:
    cut = int(at * len(text))
    return {
        "truncate": text[:cut],
        "overwrite": text[:cut] + junk + text[cut + len(junk) :],
        "insert": text[:cut] + junk + text[cut:],
        "drop line": b"\n".join(line for i, line in enumerate(text.split(b"\n")) if i != int(at * 5)),
    }[how]


@SETTINGS
@given(
    which=st.sampled_from(["Beaker_1.txt", "Beaker_1_confidence.txt"]),
    how=st.sampled_from(["truncate", "overwrite", "insert", "drop line"]),
    at=st.floats(0.0, 1.0, exclude_max=True),
    junk=st.binary(min_size=1, max_size=6) | st.sampled_from([b"nan", b"x", b"\t\t", b"1e999", b"\xff\xfe", b"\n\n"]),
    with_record=st.booleans(),
)
def test_a_damaged_results_or_confidence_file_is_a_clear_error_or_still_scores(
    tracked, tmp_path_factory, which, how, at, junk, with_record
):
    """Whatever happens to a box or confidence file, ``evaluate`` and ``evaluate_longterm`` give scores or a
    FusionAdapterError naming the file; a recorded run's checksums cover both files, so a scorer that reads a
    changed one refuses it (OPE reads the boxes only, the long-term scores both)."""
    root, results = tracked
    folder = tmp_path_factory.mktemp("damaged") / "shift"
    shutil.copytree(results, folder)
    path = folder / which
    original = path.read_bytes()
    path.write_bytes(_damage(original, how, at, junk))
    changed = path.read_bytes() != original
    if not with_record:
        for record in folder.glob("*_record.json"):
            record.unlink()
    dataset = fa.data.load_totb(root)
    for score, reads in ((fa.eval.evaluate, ("Beaker_1.txt",)), (fa.eval.evaluate_longterm, (which,))):
        try:
            score(dataset, {"shift": folder})
        except fa.FusionAdapterError as exc:
            assert folder.name in str(exc) or which in str(exc) or "Beaker_1" in str(exc), str(exc)
        else:
            assert not (with_record and changed and which in reads), f"{score.__name__} scored a changed {which}"
