"""The runner: pytracking-format results, resume, sharding over workers and ranks, bad frames."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_adapter.data import load_totb
from fusion_adapter.eval import Tracker, read_results, run_tracker
from fusion_adapter.eval.runner import is_finished, times_path
from tests.helpers import make_totb


class ShiftTracker:
    """Returns the initial box moved 1 px right per frame; counts its calls."""

    def __init__(self) -> None:
        self.box = None
        self.calls = 0

    def initialize(self, image: np.ndarray, box: tuple[float, float, float, float]) -> None:
        assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
        self.box = list(box)

    def track(self, image: np.ndarray):
        self.calls += 1
        self.box[0] += 1.7
        return tuple(self.box), 0.9


@pytest.fixture()
def dataset(tmp_path):
    return load_totb(make_totb(tmp_path / "totb", classes=("Beaker", "Bulb"), per_class=2, n=4))


def test_protocol_is_structural():
    assert isinstance(ShiftTracker(), Tracker)


def test_results_files_and_resume(dataset, tmp_path):
    out = tmp_path / "results"
    tracker = ShiftTracker()
    summary = run_tracker(tracker, dataset, out, progress=False)
    assert summary.tracked == dataset.names and summary.frames == 16 and tracker.calls == 12
    text = (out / "Beaker_1.txt").read_text().splitlines()
    assert text[0] == "2\t3\t10\t8"  # the initial box, tab separated integers
    assert text[2] == "5\t3\t10\t8"  # 2 + 2 * 1.7 = 5.4, truncated as pytracking does
    np.testing.assert_array_equal(read_results(out / "Beaker_1.txt")[1], [3, 3, 10, 8])
    times = np.loadtxt(times_path(out, "Beaker_1"))
    assert times.shape == (4,) and (times >= 0).all()
    assert not list(out.glob(".*tmp"))  # no temporary files left
    again = ShiftTracker()
    resumed = run_tracker(again, dataset, out, progress=False)
    assert resumed.tracked == [] and resumed.already_done == dataset.names and again.calls == 0
    (out / "Bulb_2.txt").unlink()
    assert not is_finished(out, dataset["Bulb_2"])
    assert run_tracker(ShiftTracker(), dataset, out, progress=False).tracked == ["Bulb_2"]


def test_factory_per_sequence_and_worker_processes(dataset, tmp_path):
    made = []

    def factory():
        made.append(1)
        return ShiftTracker()

    run_tracker(factory, dataset, tmp_path / "one", progress=False)
    assert len(made) == 4
    assert run_tracker(ShiftTracker, dataset, tmp_path / "cls", progress=False).frames == 16  # a class is a factory
    summary = run_tracker(factory, dataset, tmp_path / "two", workers=2, progress=False)
    assert sorted(summary.tracked) == sorted(dataset.names) and summary.frames == 16
    for name in dataset.names:
        assert (tmp_path / "one" / f"{name}.txt").read_text() == (tmp_path / "two" / f"{name}.txt").read_text()


def test_torchrun_ranks_take_strided_shards(dataset, tmp_path, monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    summary = run_tracker(ShiftTracker(), dataset, tmp_path / "r", progress=False)
    assert summary.tracked == dataset.names[1::2]
    monkeypatch.setenv("RANK", "0")
    assert run_tracker(ShiftTracker(), dataset, tmp_path / "r", progress=False).tracked == dataset.names[0::2]
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(ValueError, match="RANK=2 is not in range"):
        run_tracker(ShiftTracker(), dataset, tmp_path / "r", progress=False)


def test_unreadable_frame_is_skipped_or_raised(dataset, tmp_path):
    (dataset["Bulb_1"].frames.paths[2]).write_bytes(b"broken")
    summary = run_tracker(ShiftTracker(), dataset, tmp_path / "s", on_error="skip", progress=False)
    assert "Bulb_1" not in summary.tracked and summary.skipped[0].name == "Bulb_1"
    assert "cannot decode frame" in summary.skipped[0].reason and "skipped Bulb_1" in str(summary)
    assert not (tmp_path / "s" / "Bulb_1.txt").exists()
    with pytest.raises(Exception, match="cannot decode frame"):
        run_tracker(ShiftTracker(), dataset, tmp_path / "s", progress=False)


def test_tracker_returning_garbage_is_a_clear_error(dataset, tmp_path):
    class Broken(ShiftTracker):
        def track(self, image):
            return "lost"

    class ArrayBox(ShiftTracker):
        def track(self, image):
            box, score = super().track(image)
            return np.array(box), score

    with pytest.raises(TypeError, match=r"must return \(\(x, y, w, h\), score\)"):
        run_tracker(Broken(), dataset, tmp_path / "b", progress=False)
    assert run_tracker(ArrayBox(), dataset, tmp_path / "a", progress=False).frames == 16
    with pytest.raises(TypeError, match="needs a tracker"):
        run_tracker(42, dataset, tmp_path / "b", progress=False)


def test_results_written_from_python_name_what_made_them_and_never_mix(dataset, tmp_path):
    """Regression: run_tracker(fused.online_tracker(), ...) recorded tracker 'ToMPTracker', adapter None for the
    fused and the frozen tracker alike, and the fused tracker run into a folder of frozen results reported them
    as already finished and tracked nothing."""
    import json

    import fusion_adapter as fa
    from tests.helpers import save_tiny_fused_adapter

    out = tmp_path / "results"
    frozen = fa.trackers.create_tracker("tomp_tiny", pretrained=True)
    run_tracker(frozen, dataset, out, progress=False)
    record = json.loads((out / "Beaker_1_record.json").read_text())
    assert (record["tracker"], record["adapter"], record["adapter_sha256"]) == ("tomp_tiny", None, None)
    directory = save_tiny_fused_adapter(tmp_path / "run" / "adapter")
    model = fa.load_fused(directory, pretrained=True)
    fused = model.online_tracker()
    with pytest.raises(fa.FusionAdapterError, match="is already there but was made with adapter_sha256 None"):
        run_tracker(fused, dataset, out, progress=False)
    # Regression: the same tracker run inside fused.disabled() (the frozen tracker) was recorded as the fused one
    with model.disabled():
        run_tracker(fused, dataset, tmp_path / "disabled", progress=False)
        assert run_tracker(fused, dataset, out, progress=False).already_done == [s.name for s in dataset]  # frozen fits
    record = json.loads((tmp_path / "disabled" / "Beaker_1_record.json").read_text())
    assert (record["tracker"], record["adapter"], record["adapter_sha256"]) == ("tomp_tiny", None, None)
    with pytest.raises(fa.FusionAdapterError, match="is already there but was made with adapter_sha256 None"):
        run_tracker(fused, dataset, tmp_path / "disabled", progress=False)
    run_tracker(fused, dataset, tmp_path / "fused", progress=False)
    record = json.loads((tmp_path / "fused" / "Beaker_1_record.json").read_text())
    info = fa.load_adapter(directory)[1]
    assert (record["tracker"], record["adapter"], record["adapter_sha256"]) == (
        "tomp_tiny", str(directory.resolve()), info.adapter_sha256)  # fmt: skip


def test_frozen_results_name_the_weights_so_two_releases_of_a_network_never_mix(dataset, tmp_path):
    """Regression: a frozen tracker's records named only its binding, so after a bundled network was replaced by
    a better release, a folder of the old release's results was kept as finished (the demo reuses its folders)."""
    import json

    import torch

    import fusion_adapter as fa
    from fusion_adapter.state_dict import network_digest
    from tests.helpers import save_tiny_fused_adapter

    out = tmp_path / "results"
    frozen = fa.trackers.create_tracker("tomp_tiny", pretrained=True)
    run_tracker(frozen, dataset, out, progress=False)
    digest = json.loads((out / "Beaker_1_record.json").read_text())["network_sha256"]
    assert digest == network_digest(fa.trackers.create("tomp_tiny", pretrained=True))
    torch.manual_seed(0)
    other_release = fa.trackers.create_tracker("tomp_tiny")
    refused = rf"made with network_sha256 '{digest}' \(this run: '[0-9a-f]{{64}}'\)"
    with pytest.raises(fa.FusionAdapterError, match=refused):
        run_tracker(other_release, dataset, out, progress=False)
    model = fa.load_fused(save_tiny_fused_adapter(tmp_path / "run" / "adapter"), pretrained=True)
    with model.disabled():  # the frozen tracker: its records carry the same weights' digest
        summary = run_tracker(model.online_tracker(), dataset, out, progress=False)
    assert summary.already_done == [s.name for s in dataset]


HANG_SCRIPT = """
import sys, torch
import fusion_adapter as fa
from fusion_adapter.data import load_totb

torch.set_num_threads(2)
tracker = fa.trackers.create_tracker("tomp_tiny", pretrained=True)
dataset = load_totb(sys.argv[1])
tracker.initialize(dataset[0].frame(0), dataset[0].init_box)  # the parent computes with 2 threads: OpenMP's pool
tracker.track(dataset[0].frame(1))                            # now exists, and forked children inherit its state
summary = fa.eval.run_tracker(tracker, dataset, sys.argv[2], workers=2, progress=False)
print(summary.workers, summary.threads, len(summary.tracked))
"""


def test_workers_given_a_tracker_object_finish_while_torch_uses_two_threads(tmp_path):
    """Regression: run_tracker(tracker, ..., workers=2) after torch had computed with 2 threads forked workers that
    inherited 2 threads and waited forever on GNU OpenMP's futex. One thread per forked worker is the default now."""
    import subprocess
    import sys
    from pathlib import Path

    root = make_totb(tmp_path / "totb", classes=("Beaker", "Bulb"), per_class=2, n=4)
    repo = Path(__file__).resolve().parents[1]
    try:
        done = subprocess.run(
            [sys.executable, "-c", HANG_SCRIPT, str(root), str(tmp_path / "out")], cwd=repo, capture_output=True,
            text=True, timeout=180, env={**__import__("os").environ, "OMP_NUM_THREADS": "2"},
        )  # fmt: skip
    except subprocess.TimeoutExpired:
        pytest.fail("run_tracker with 2 workers hung (forked workers waiting on OpenMP)")
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["2", "1", "4"]  # 2 workers x 1 thread, every sequence tracked
    record = __import__("json").loads((tmp_path / "out" / "Beaker_1_record.json").read_text())
    assert record["threads"] == 1


class UnpicklableTracker(ShiftTracker):
    def __init__(self) -> None:
        super().__init__()
        self.on_frame = lambda: None  # a lambda does not pickle, as a fused model's hooks and locks do not


def test_threads_are_shared_out_over_workers_and_recorded(dataset, tmp_path):
    import json

    import torch

    from fusion_adapter.threads import threads_per_worker

    before = torch.get_num_threads()
    torch.set_num_threads(4)  # a 4-core budget; no computation runs in this process while it holds
    try:
        assert threads_per_worker(1) == 4 and threads_per_worker(2) == 2 and threads_per_worker(8) == 1
        alone = run_tracker(ShiftTracker(), dataset, tmp_path / "one", progress=False, threads=3)
        assert (alone.workers, alone.threads) == (1, 3) and torch.get_num_threads() == 4  # given back after the run
        assert json.loads((tmp_path / "one" / "Bulb_2_record.json").read_text())["threads"] == 3
        # 2 threads per worker: the workers are spawned, which needs a tracker that pickles
        spawned = run_tracker(ShiftTracker(), dataset, tmp_path / "spawned", workers=2, progress=False)
        assert (spawned.workers, spawned.threads) == (2, 2) and "2 workers x 2 threads" in str(spawned)
        assert json.loads((tmp_path / "spawned" / "Beaker_1_record.json").read_text())["threads"] == 2
        # one that does not pickle is forked with one thread each by default, and refused when 2 were asked for
        forked = run_tracker(UnpicklableTracker(), dataset, tmp_path / "forked", workers=2, progress=False)
        assert (forked.workers, forked.threads) == (2, 1)
        with pytest.raises(ValueError, match=r"does not pickle .*pass threads=1"):
            run_tracker(UnpicklableTracker(), dataset, tmp_path / "refused", workers=2, threads=2, progress=False)
    finally:
        torch.set_num_threads(before)
    for name in dataset.names:
        assert (tmp_path / "one" / f"{name}.txt").read_text() == (tmp_path / "spawned" / f"{name}.txt").read_text()
    with pytest.raises(ValueError, match="threads must be a whole number >= 1"):
        run_tracker(ShiftTracker(), dataset, tmp_path / "bad", threads=0, progress=False)
