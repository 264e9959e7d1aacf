"""Issue 14 (data and evaluation): nothing silent, nothing lost.

Each test reproduces a fault that used to pass unnoticed: a truncated JPEG tracked as if whole, results
scored on a benchmark they were not made on, frames after the last box dropped without a word, a
zero-width first box failing deep inside a tracker, a mistyped split name without a suggestion.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import fusion_adapter as fa
from fusion_adapter.cli import main
from fusion_adapter.data import (
    DatasetError,
    DataWarning,
    FrameReadError,
    TrackingSequence,
    get_split,
    load_image_folder,
    load_totb,
    load_video,
)
from fusion_adapter.data.sequence import ImageFrames, jpeg_is_complete, read_image
from fusion_adapter.errors import FusionAdapterError, UnknownNameError
from fusion_adapter.eval import (
    ResultsMismatchError,
    evaluate,
    read_record,
    results_path,
    run_tracker,
    write_results,
)
from fusion_adapter.eval.runner import record_path
from tests.helpers import SIZE, frame_image, make_totb, write_sequence


class ShiftTracker:
    """Moves the initial box 1 px right per frame; counts initialisations."""

    def __init__(self) -> None:
        self.box: list[float] = []
        self.initialised = 0

    def initialize(self, image: np.ndarray, box: tuple[float, float, float, float]) -> None:
        self.initialised += 1
        self.box = list(box)

    def track(self, image: np.ndarray):
        self.box[0] += 1.0
        return tuple(self.box), 1.0


def truncate(path: Path, keep: float = 0.6) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def noisy_jpeg(path: Path) -> bytes:
    """A JPEG big enough that a cut leaves a decodable top (noise defeats compression)."""
    image = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    ok, buffer = cv2.imencode(".jpg", image)
    assert ok
    path.write_bytes(buffer.tobytes())
    return buffer.tobytes()


# --- item 1: a frame that does not decode completely is an error naming the file -------------------------------


def test_truncated_jpeg_frame_is_an_error_naming_the_file(tmp_path):
    seq_dir = write_sequence(tmp_path / "Bulb" / "Bulb_1", 4)
    frame = seq_dir / "img" / "00003.jpg"
    noisy_jpeg(frame)
    truncate(frame)
    sequence = load_totb(tmp_path)["Bulb_1"]  # frames are decoded on demand
    with pytest.raises(FrameReadError, match="truncated") as info:
        sequence.frame(2)
    assert str(frame) in str(info.value) and "FF D9" in str(info.value)
    with pytest.raises(FrameReadError, match=r"00003\.jpg is truncated"):
        load_totb(tmp_path, check_frames=True)
    skipped = load_totb(tmp_path, check_frames=True, on_error="skip")
    assert len(skipped) == 0 and "00003.jpg is truncated" in skipped.skipped[0].reason
    assert "00003.jpg is truncated" in skipped.summary()


def test_runner_skips_or_raises_on_a_truncated_frame(tmp_path):
    dataset = load_totb(make_totb(tmp_path / "totb", classes=("Bulb",), per_class=2, n=4))
    frame = dataset["Bulb_2"].frames.paths[3]
    noisy_jpeg(frame)
    truncate(frame)
    summary = run_tracker(ShiftTracker(), dataset, tmp_path / "skip", on_error="skip", progress=False)
    assert summary.tracked == ["Bulb_1"] and summary.skipped[0].name == "Bulb_2"
    assert "truncated" in summary.skipped[0].reason and str(frame) in summary.skipped[0].reason
    assert not results_path(tmp_path / "skip", "Bulb_2").exists()
    with pytest.raises(FrameReadError, match="truncated"):
        run_tracker(ShiftTracker(), dataset, tmp_path / "raise", progress=False)


def test_jpeg_completeness_check(tmp_path):
    whole = noisy_jpeg(tmp_path / "a.jpg")
    assert jpeg_is_complete(whole)
    assert read_image(tmp_path / "a.jpg").shape == (96, 128, 3)
    for keep in (0.01, 0.3, 0.9, 0.999):
        assert not jpeg_is_complete(whole[: int(len(whole) * keep)])
    # data appended after the end marker (e.g. a motion photo's video) is allowed
    (tmp_path / "appended.jpg").write_bytes(whole + b"\x00" * 64 + b"trailing data")
    assert read_image(tmp_path / "appended.jpg").shape == (96, 128, 3)
    # an FF D9 inside a header segment (an EXIF thumbnail's end) does not make a cut file whole
    comment = b"\xff\xfe" + (2 + 6).to_bytes(2, "big") + b"\xff\xd9\xff\xd9ab"
    with_comment = whole[:2] + comment + whole[2:]
    assert jpeg_is_complete(with_comment) and not jpeg_is_complete(with_comment[: len(with_comment) // 2])
    assert jpeg_is_complete(whole[:2] + whole)  # a doubled start marker, as some encoders write
    ok, buffer = cv2.imencode(".jpg", read_image(tmp_path / "a.jpg"), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    progressive = buffer.tobytes()
    assert progressive.count(b"\xff\xda") > 1  # several scans
    assert jpeg_is_complete(progressive) and not jpeg_is_complete(progressive[: int(len(progressive) * 0.8)])


def test_truncated_png_frame_and_mask_are_errors(tmp_path):
    seq_dir = write_sequence(tmp_path / "Beaker_1", 3, masks=True, ext=".png")
    truncate(seq_dir / "img" / "00002.png")
    truncate(seq_dir / "mask" / "00003.png", keep=0.5)
    sequence = load_totb(tmp_path)["Beaker_1"]
    with pytest.raises(FrameReadError, match=r"00002\.png"):
        sequence.frame(1)
    with pytest.raises(FrameReadError, match=r"mask .*00003\.png"):
        sequence.mask(2)
    assert sequence.frame(0).shape == (*SIZE, 3) and sequence.mask(0).shape == SIZE


# --- item 2: results record what they were made on; eval refuses a mismatch -------------------------------------


@pytest.fixture()
def benchmark(tmp_path):
    return load_totb(make_totb(tmp_path / "totb", classes=("Beaker", "Bulb"), per_class=1, n=4), split="videos:1")


def test_runner_records_what_results_were_made_on(benchmark, tmp_path):
    out = tmp_path / "results"
    provenance = {"tracker": "shift", "adapter": tmp_path / "adapter", "adapter_sha256": "ab" * 32, "note": [1, 2]}
    run_tracker(ShiftTracker(), benchmark, out, progress=False, provenance=provenance, workers=2)
    record = read_record(out, "Bulb_1")
    assert record_path(out, "Bulb_1") == out / "Bulb_1_record.json"
    assert record["frames"] == 4 and record["first_box"] == [2.0, 3.0, 10.0, 8.0]
    assert record["dataset_root"] == str((tmp_path / "totb").resolve()) and record["split"] == "videos:1"
    assert record["tracker"] == "shift" and record["adapter"] == str(tmp_path / "adapter")
    assert record["adapter_sha256"] == "ab" * 32 and record["precision"] == "float32" and record["note"] == [1, 2]
    assert record["results_sha256"] == hashlib.sha256((out / "Bulb_1.txt").read_bytes()).hexdigest()
    assert not list(out.glob(".*tmp"))
    default = run_tracker(ShiftTracker(), benchmark, tmp_path / "default", progress=False)
    assert read_record(default.results_dir, "Beaker_1")["tracker"] == "ShiftTracker"
    with pytest.raises(FusionAdapterError, match="filled in per sequence"):
        run_tracker(ShiftTracker(), benchmark, tmp_path / "x", progress=False, provenance={"frames": 3})
    with pytest.raises(FusionAdapterError, match="JSON data"):
        run_tracker(ShiftTracker(), benchmark, tmp_path / "x", progress=False, provenance={"obj": object()})


def test_eval_refuses_results_of_another_benchmark_unless_forced(benchmark, tmp_path):
    out = tmp_path / "results"
    run_tracker(ShiftTracker(), benchmark, out, progress=False)
    assert evaluate(benchmark, {"shift": out}).adjusted == {}
    longer = load_totb(make_totb(tmp_path / "longer", classes=("Beaker", "Bulb"), per_class=1, n=6))
    with pytest.raises(ResultsMismatchError, match="tracked on 4 frames, the dataset has 6") as info:
        evaluate(longer, {"shift": out})
    message = str(info.value)
    assert "sequence Beaker_1" in message and "1 more sequence(s)" in message and "force=True" in message
    assert str((tmp_path / "totb").resolve()) in message  # where they were made
    forced = evaluate(longer, {"shift": out}, force=True)
    assert len(forced.adjusted["shift"]) == 2 and "scored anyway" in forced.adjusted["shift"][0]
    moved = tmp_path / "moved"
    make_totb(moved, classes=("Beaker", "Bulb"), per_class=1, n=4)
    (moved / "Bulb" / "Bulb_1" / "groundtruth.txt").write_text("\n".join(["7,3,10,8"] * 4) + "\n")
    differs = r"sequence Bulb_1: its first box was \(2, 3, 10, 8\), the dataset's is \(7, 3"
    with pytest.raises(ResultsMismatchError, match=differs):
        evaluate(load_totb(moved), {"shift": out})


def test_results_changed_after_the_run_are_refused(benchmark, tmp_path):
    out = tmp_path / "results"
    run_tracker(ShiftTracker(), benchmark, out, progress=False)
    path = out / "Beaker_1.txt"
    path.write_text(path.read_text().replace("\t8\n", "\t9\n"))
    with pytest.raises(ResultsMismatchError, match="Beaker_1.txt was changed after the run"):
        evaluate(benchmark, {"shift": out})
    assert "Beaker_1" in evaluate(benchmark, {"shift": out}, force=True)["shift"].per_sequence
    write_results(out, "Beaker_1", benchmark["Beaker_1"].gt_boxes, [0.0] * 4)  # no record: a stale one goes
    assert read_record(out, "Beaker_1") is None and evaluate(benchmark, {"shift": out}).adjusted == {}
    record_path(out, "Bulb_1").write_text("{not json")
    with pytest.raises(FusionAdapterError, match="not a readable results record"):
        evaluate(benchmark, {"shift": out})


def test_foreign_results_of_another_length_need_pad(benchmark, tmp_path):
    foreign = tmp_path / "pytracking"
    for sequence in benchmark:
        write_results(foreign, sequence.name, sequence.gt_boxes[:3], [0.0] * 3)  # one frame short, no record
    with pytest.raises(ResultsMismatchError, match="3 result rows for 4 ground-truth frames") as info:
        evaluate(benchmark, {"foreign": foreign})
    assert "pad=True (--pad-results)" in str(info.value) and "carry no record" in str(info.value)
    padded = evaluate(benchmark, {"foreign": foreign}, pad=True)
    assert len(padded.adjusted["foreign"]) == 2 and "padded with zero boxes or cut" in padded.adjusted["foreign"][0]
    bulb = benchmark["Bulb_1"]
    short = fa.eval.ope(bulb.gt_boxes[:3], bulb.gt_boxes, valid=bulb.visible)  # the metric pads with failures
    assert padded["foreign"].per_sequence["Bulb_1"].success_auc == pytest.approx(short.success_auc)
    assert short.success_auc < fa.eval.ope(bulb.gt_boxes, bulb.gt_boxes, valid=bulb.visible).success_auc


def test_resume_refuses_a_folder_made_by_another_tracker(benchmark, tmp_path):
    out = tmp_path / "results"
    run_tracker(ShiftTracker(), benchmark, out, progress=False, provenance={"tracker": "plain"})
    again = ShiftTracker()
    assert run_tracker(again, benchmark, out, progress=False, provenance={"tracker": "plain"}).already_done
    assert again.initialised == 0
    with pytest.raises(FusionAdapterError, match=r"made with tracker 'plain' \(this run: 'fused'\)"):
        run_tracker(ShiftTracker(), benchmark, out, progress=False, provenance={"tracker": "fused"})
    with pytest.raises(FusionAdapterError, match="adapter_sha256 None"):
        run_tracker(ShiftTracker(), benchmark, out, progress=False,
                    provenance={"tracker": "plain", "adapter_sha256": "cd" * 32})  # fmt: skip


def test_eval_command_refuses_forces_and_pads(benchmark, tmp_path, capsys):
    out = tmp_path / "results"
    run_tracker(ShiftTracker(), benchmark, out, progress=False)
    longer = make_totb(tmp_path / "longer", classes=("Beaker", "Bulb"), per_class=1, n=5)
    args = ["eval", "--dataset-root", str(longer), "--results", f"shift={out}"]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: result set 'shift'") and "--force" in err and err.count("\n") == 1
    assert main([*args, "--force"]) == 0
    assert "2 sequence(s) do not fit the benchmark and were scored as asked" in capsys.readouterr().out
    foreign = tmp_path / "foreign"
    for sequence in benchmark:
        write_results(foreign, sequence.name, sequence.gt_boxes, [0.0] * 4)
    args = ["eval", "--dataset-root", str(longer), "--results", f"foreign={foreign}"]
    assert main(args) == 1 and "--pad-results" in capsys.readouterr().err
    assert main([*args, "--pad-results"]) == 0


def test_track_command_records_tracker_and_adapter_checksum(synthetic_tiny, tmp_path, capsys):
    torch.manual_seed(0)
    adapter = fa.FeatureFusionAdapter(
        main_dim=64, side_dims=(128,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64
    )
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    fa.save_adapter(tmp_path / "adapter", adapter, tracker="tomp_tiny", side=side)
    identity = json.loads((tmp_path / "adapter" / "adapter.json").read_text())["adapter_sha256"]
    common = ["--dataset-root", str(synthetic_tiny), "--split", "classes:Beaker&videos:1", "--pretrained"]
    assert main(["track", "--adapter", str(tmp_path / "adapter"), *common, "--out", str(tmp_path / "fused")]) == 0
    record = read_record(tmp_path / "fused", "Beaker_1")
    assert record["tracker"] == "tomp_tiny" and record["adapter_sha256"] == identity  # weights and settings
    assert record["adapter"] == str((tmp_path / "adapter").resolve()) and record["pretrained"] is True
    assert record["split"] == "classes:Beaker&videos:1" and record["precision"] == "float32"
    assert main(["track", "--tracker", "tomp_tiny", *common, "--out", str(tmp_path / "fused"), "--resume"]) == 1
    assert "is already there but was made with" in capsys.readouterr().err  # the frozen tracker would mix in


# --- item 3: frames after the last ground-truth box are reported --------------------------------------------------


def test_frames_after_the_last_box_warn_and_show_in_the_summary(tmp_path):
    write_sequence(tmp_path / "Bulb" / "Bulb_1", 6, boxes=["1,2,10,8"] * 4, flags=False)
    write_sequence(tmp_path / "Flask" / "Flask_2", 3, flags=False)
    with pytest.warns(DataWarning, match=r"sequence Bulb_1: 2 frame\(s\) after the last ground-truth box") as caught:
        dataset = load_totb(tmp_path)
    assert len(caught) == 1 and caught[0].filename == __file__  # points at the caller, not the library
    assert "groundtruth.txt has 4 boxes for 6 frames" in str(caught[0].message)
    assert len(dataset["Bulb_1"]) == 4 and dataset["Bulb_1"].meta["unannotated_frames"] == 2
    summary = dataset.summary()
    assert "not used: 2 frame(s) after the last ground-truth box in 1 sequence(s)" in summary
    assert "Bulb_1: 2 frame(s) after frame 4" in summary
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_totb(tmp_path, split="classes:Flask")  # the warning is for the sequences a split keeps
    assert issubclass(DataWarning, UserWarning)


def test_video_frames_after_the_last_box_warn(tmp_path):
    video = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (SIZE[1], SIZE[0]))
    for i in range(5):
        writer.write(frame_image(i))
    writer.release()
    (tmp_path / "walk.txt").write_text("\n".join(["1,2,10,8"] * 3) + "\n")
    with pytest.warns(DataWarning, match=r"walk: 2 frame\(s\) after the last ground-truth box"):
        dataset = load_video(video)
    assert len(dataset[0]) == 3 and "walk: 2 frame(s) after frame 3" in dataset.summary()


# --- item 10: a zero-width first box names the file and line; unknown splits get a suggestion --------------------


def test_zero_width_first_box_names_the_file_and_line(tmp_path):
    seq_dir = write_sequence(tmp_path / "Bulb_1", 3, boxes=["5,5,0,8", "5,5,10,8", "5,5,10,8"])
    with pytest.raises(DatasetError, match="first frame's box .* zero width or height") as info:
        load_totb(tmp_path)
    assert info.value.path == seq_dir / "groundtruth.txt" and info.value.line == 1
    assert f"{seq_dir / 'groundtruth.txt'}:1:" in str(info.value)
    skipped = load_image_folder(seq_dir, on_error="skip")
    assert len(skipped) == 0 and "groundtruth.txt:1:" in skipped.skipped[0].reason
    write_sequence(tmp_path / "Bulb_1", 3, boxes=["5,5,10,8", "5,5,0,0", "5,5,10,8"])  # later rows may be empty
    assert load_totb(tmp_path)["Bulb_1"].invalid.tolist() == [False, True, False]


def test_runner_checks_the_first_box_before_tracking(tmp_path):
    seq_dir = write_sequence(tmp_path / "Bulb_1", 3, flags=False)
    frames = ImageFrames(tuple(sorted((seq_dir / "img").iterdir())))
    bad = TrackingSequence("Bulb_1", frames, [[5, 5, 0, 8]] * 3, [False] * 3,
                           meta={"groundtruth": seq_dir / "groundtruth.txt"})  # fmt: skip
    good = TrackingSequence("Good_1", frames, [[5, 5, 10, 8]] * 3, [False] * 3)
    tracker = ShiftTracker()
    with pytest.raises(DatasetError, match=r"groundtruth\.txt:1: sequence Bulb_1: the first frame's box"):
        run_tracker(tracker, [good, bad], tmp_path / "r", progress=False)
    assert tracker.initialised == 0  # refused at the start, not after tracking the others
    summary = run_tracker(tracker, [good, bad], tmp_path / "r", on_error="skip", progress=False)
    assert summary.tracked == ["Good_1"] and summary.skipped[0].name == "Bulb_1"
    nan = TrackingSequence("Nan_1", frames, [[np.nan, 5, 10, 8]] * 3, [False] * 3)
    with pytest.raises(DatasetError, match="sequence Nan_1"):
        run_tracker(tracker, [nan], tmp_path / "r", progress=False)


@pytest.mark.parametrize(
    ("name", "suggestion"),
    [
        ("totem_test", "totem-test"),
        ("train", "totem-train"),
        ("video:1-3", "videos:1-3"),
        ("Classes:Bulb", "classes:Bulb"),
    ],
)
def test_unknown_split_names_get_a_close_match(name, suggestion):
    with pytest.raises(UnknownNameError, match=f"unknown split '{name}' \\(did you mean '{suggestion}'\\?\\)") as info:
        get_split(name)
    assert isinstance(info.value, KeyError) and isinstance(info.value, FusionAdapterError)
    with pytest.raises(UnknownNameError) as info:
        get_split("classes:Bulb&totem-tset")
    assert "'totem-tset' (did you mean 'totem-test'?)" in str(info.value)


def test_unknown_split_on_the_command_line(tmp_path, capsys):
    root = make_totb(tmp_path / "totb", classes=("Bulb",), per_class=1, n=3)
    assert main(["eval", "--dataset-root", str(root), "--split", "totem_test", "--results", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: unknown split 'totem_test' (did you mean 'totem-test'?)") and err.count("\n") == 1
