"""What results were made on, checked by resume and by evaluate: dataset kind, split, sensor and its preparation, and
the confidence file (issue 25, items 4 and 6).

Regressions: results of a DepthTrack run copied into a LasHeR output folder counted as "1 already finished" and
scored against LasHeR without a note, because resume and eval compared only frame counts, first boxes and the box
file's checksum; and editing ``<seq>_confidence.txt`` after a run moved the long-term F-score unnoticed.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import fusion_adapter as fa
from fusion_adapter.cli import main
from fusion_adapter.eval import ResultsMismatchError
from tests.test_eval_runner import ShiftTracker
from tests.test_second_sensor import _write_depthtrack
from tests.faults.test_sensor_identity import _write_lasher


@pytest.fixture()
def two_benchmarks(tmp_path):
    """One sequence 'walker' in DepthTrack's layout and one in LasHeR's: same frame count and first box."""
    depthtrack = fa.data.load_depthtrack(_write_depthtrack(tmp_path / "DepthTrack", name="walker"))
    lasher = fa.data.load_lasher(_write_lasher(tmp_path / "LasHeR", name="walker"))
    assert len(depthtrack["walker"]) == len(lasher["walker"])
    np.testing.assert_array_equal(depthtrack["walker"].gt_boxes[0], lasher["walker"].gt_boxes[0])
    return depthtrack, lasher


def _edit_record(folder, name, **changes):
    path = folder / f"{name}_record.json"
    record = json.loads(path.read_text())
    for key, value in changes.items():
        if value is None:
            record.pop(key, None)
        else:
            record[key] = value
    path.write_text(json.dumps(record))


def test_depthtrack_results_in_a_lasher_folder_are_neither_finished_nor_scored_silently(two_benchmarks, tmp_path):
    depthtrack, lasher = two_benchmarks
    made = tmp_path / "results" / "depthtrack"
    fa.eval.run_tracker(ShiftTracker(), depthtrack, made, progress=False)
    copied = tmp_path / "results" / "lasher"
    shutil.copytree(made, copied)
    tracker = ShiftTracker()
    with pytest.raises(fa.FusionAdapterError, match=r"walker.txt is already there but was made with a record saying "
                       r"it was tracked on a dataset of kind 'depthtrack', this one is 'lasher'.*second sensor "
                       r"differs: modality 'depth' where 'thermal' is expected"):  # fmt: skip
        fa.eval.run_tracker(tracker, lasher, copied, progress=False)
    assert tracker.calls == 0
    for score in (fa.eval.evaluate, fa.eval.evaluate_rgbt, fa.eval.evaluate_longterm):
        with pytest.raises(ResultsMismatchError, match=r"result set 'depthtrack': .*walker.txt does not fit the "
                           r"benchmark: sequence walker: it was tracked on a dataset of kind 'depthtrack'.*"
                           r"--force"):  # fmt: skip
            score(lasher, {"depthtrack": made})
    forced = fa.eval.evaluate(lasher, {"depthtrack": made}, force=True)
    assert "kind 'depthtrack'" in forced.adjusted["depthtrack"][0]
    # the same benchmark, results in any split that takes the sequence: scored as before
    assert fa.eval.evaluate(depthtrack, {"depthtrack": made}).adjusted == {}


def test_another_preparation_of_the_same_sensor_and_a_split_that_does_not_take_the_sequence(two_benchmarks, tmp_path):
    """Resume refuses a folder made from another depth form (a folder never mixes inputs); eval scores it with a
    note, since the ground truth does not depend on how depth was prepared."""
    depthtrack, _ = two_benchmarks
    gray = tmp_path / "gray"
    fa.eval.run_tracker(ShiftTracker(), depthtrack, gray, progress=False)
    jet = fa.data.load_depthtrack(depthtrack.root, depth={"form": "jet"})
    with pytest.raises(fa.FusionAdapterError, match=r"sensor was prepared otherwise: channels 1 where 3 is expected"):
        fa.eval.run_tracker(ShiftTracker(), jet, gray, progress=False)
    notes = fa.eval.evaluate(jet, {"gray": gray}).notes["gray"]
    assert len(notes) == 1 and "1 sequence(s) were tracked on the sensor prepared otherwise (e.g. walker: " in notes[0]
    assert "'form': 'gray'} where {" in notes[0] and "scored, as their ground truth is the same" in notes[0]
    _edit_record(gray, "walker", split="names:Cup*")
    with pytest.raises(ResultsMismatchError, match=r"split 'names:Cup\*', which does not take sequence walker"):
        fa.eval.evaluate(depthtrack, {"gray": gray})
    _edit_record(gray, "walker", split="names:walk*&names:!Cup*")  # a split the sequence is in: it fits
    assert fa.eval.evaluate(depthtrack, {"gray": gray}).adjusted == {}
    _edit_record(gray, "walker", aux="depth")  # a damaged record: an error, never a traceback
    with pytest.raises(ResultsMismatchError, match="its record's aux 'depth' is not a sensor description"):
        fa.eval.evaluate(depthtrack, {"gray": gray})


def test_records_of_older_releases_are_kept_and_scored_with_a_note_saying_what_was_not_checked(
    two_benchmarks, tmp_path, capsys
):
    depthtrack, _ = two_benchmarks
    out = tmp_path / "old"
    fa.eval.run_tracker(ShiftTracker(), depthtrack, out, progress=False)
    _edit_record(out, "walker", dataset=None, split=None, aux=None, confidence_sha256=None)
    tracker = ShiftTracker()
    summary = fa.eval.run_tracker(tracker, depthtrack, out, progress=False)
    assert summary.already_done == ["walker"] and tracker.calls == 0
    assert summary.unchecked == {"walker": ["the dataset kind", "the split", "the sensor"]}
    assert "kept without checking the dataset kind, the sensor, the split (e.g. walker)" in str(summary)
    evaluation = fa.eval.evaluate(depthtrack, {"old": out})
    assert evaluation.notes == {"old": ["1 record(s) could not show the dataset kind, the sensor, the split (e.g. "
                                        "walker); scored"]}  # fmt: skip
    assert "the confidences" in fa.eval.evaluate_longterm(depthtrack, {"old": out}).notes["old"][0]
    assert main(["eval", "--dataset", "depthtrack", "--dataset-root", str(depthtrack.root), "--results",
                 f"old={out}"]) == 0  # fmt: skip
    assert "old: note: 1 record(s) could not show the dataset kind" in capsys.readouterr().out


def test_a_confidence_file_edited_after_the_run_is_refused_like_an_edited_box_file(two_benchmarks, tmp_path):
    depthtrack, _ = two_benchmarks
    out = tmp_path / "results"
    fa.eval.run_tracker(ShiftTracker(), depthtrack, out, progress=False)
    before = fa.eval.evaluate_longterm(depthtrack, {"mine": out})
    scores = out / "walker_confidence.txt"
    lines = scores.read_text().splitlines()
    scores.write_text("\n".join([lines[0], "0.1", *lines[2:]]) + "\n")
    with pytest.raises(ResultsMismatchError, match="walker_confidence.txt was changed after the run"):
        fa.eval.evaluate_longterm(depthtrack, {"mine": out})
    assert fa.eval.evaluate(depthtrack, {"mine": out}).adjusted == {}  # OPE reads no confidences
    forced = fa.eval.evaluate_longterm(depthtrack, {"mine": out}, force=True)
    assert "walker_confidence.txt was changed after the run" in forced.adjusted["mine"][0]
    assert before.adjusted == {}


def test_the_eval_command_names_its_own_option_for_missing_results(two_benchmarks, tmp_path, capsys):
    depthtrack, _ = two_benchmarks
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["eval", "--dataset", "depthtrack", "--dataset-root", str(depthtrack.root), "--results",
                 str(empty)]) == 1  # fmt: skip
    assert "pass skip_missing=True (--skip-missing)" in capsys.readouterr().err
