"""Dataset readers on tiny fake datasets written with OpenCV into tmp_path."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion_adapter.data import (
    ATTRIBUTES,
    DatasetError,
    get_split,
    load_dataset,
    load_got10k,
    load_image_folder,
    load_lasot,
    load_totb,
    load_video,
    parse_boxes,
)
from tests.helpers import SIZE, frame_image, make_totb, write_sequence


def test_totb_with_class_folders(tmp_path):
    ds = load_totb(make_totb(tmp_path))
    assert ds.names == ["Beaker_1", "Beaker_2", "Bulb_1", "Bulb_2"]
    seq = ds["Beaker_2"]
    assert seq.class_name == "Beaker" and len(seq) == 4 and seq.dataset == "totb"
    assert seq.gt_boxes.shape == (4, 4) and seq.gt_boxes.dtype == np.float64
    assert seq.init_box == (2.0, 3.0, 10.0, 8.0)
    np.testing.assert_array_equal(seq.absent, [False, True, True, False])  # full occlusion | out of view
    assert seq.attributes == {"IV", "DEF"}
    image = seq.frame(3)
    assert image.shape == (*SIZE, 3) and image.dtype == np.uint8
    assert abs(int(image[..., 0].mean()) - (40 + 60)) <= 3  # red is channel 0: RGB order
    assert len(list(seq)) == 4
    assert seq.mask_paths is not None and seq.mask_paths[0].name == "00001.png"
    assert seq.mask(0).shape == SIZE
    assert ds["Bulb_1"].mask_paths is None
    assert ds.classes == ["Beaker", "Bulb"] and not ds.skipped


def test_totb_flat_layout_color_frames_and_csv_attributes(tmp_path):
    write_sequence(tmp_path / "GlassBall_3", 3, frame_dir="color", digits=8, flags=False)
    write_sequence(tmp_path / "Flask_1", 3, frame_dir="color", digits=8, flags=False)
    header = "sequence," + ",".join(ATTRIBUTES)
    (tmp_path / "attributes.csv").write_text(header + "\nGlassBall_3," + ",".join(["0"] * 11 + ["1"]) + "\n")
    ds = load_totb(tmp_path)
    assert ds.names == ["Flask_1", "GlassBall_3"]
    assert ds["GlassBall_3"].class_name == "GlassBall" and ds["GlassBall_3"].attributes == {"ARC"}
    assert ds["Flask_1"].attributes == frozenset()
    assert not ds["Flask_1"].absent.any()
    assert ds["GlassBall_3"].frames.paths[0].name == "00000001.jpg"


def test_splits_by_name(tmp_path):
    root = make_totb(tmp_path, classes=("Beaker", "GlassBall", "Bulb", "WineGlass"), per_class=3, n=2)
    train = load_totb(root, split="totem-train")
    assert {s.class_name for s in train} == {"Beaker", "GlassBall"}
    test = load_totb(root, split="totem-test")
    assert {s.class_name for s in test} == {"Bulb", "WineGlass"} and len(test) == 6
    assert load_totb(root, split="videos:2-3").names == [
        f"{c}_{k}" for c in ("Beaker", "Bulb", "GlassBall", "WineGlass") for k in (2, 3)
    ]
    assert get_split("videos:1,3").indices == {1, 3}
    with pytest.raises(ValueError, match="unknown split"):
        get_split("train")


def test_class_pattern_splits_and_intersections(tmp_path):
    root = make_totb(tmp_path, classes=("Beaker", "GlassBall", "GlassJar", "Bulb"), per_class=3, n=2)
    assert {s.class_name for s in load_totb(root, split="classes:Glass*")} == {"GlassBall", "GlassJar"}
    assert load_totb(root, split="classes:Glass*,Bulb&videos:1").names == ["Bulb_1", "GlassBall_1", "GlassJar_1"]
    expected = ["Beaker_2", "Beaker_3", "GlassBall_2", "GlassBall_3"]
    assert load_totb(root, split="totem-train&videos:2-3").names == expected
    with pytest.raises(ValueError, match="names no class"):
        get_split("classes:")
    with pytest.raises(ValueError, match="unknown split 'nonsense'"):
        get_split("videos:1&nonsense")


def test_name_pattern_splits_and_class_splits_of_classless_datasets(tmp_path):
    root = make_totb(tmp_path, classes=("Beaker", "GlassBall"), per_class=2, n=2)
    assert load_totb(root, split="names:Glass*,Beaker_2").names == ["Beaker_2", "GlassBall_1", "GlassBall_2"]
    assert load_totb(root, split="names:!Glass*").names == ["Beaker_1", "Beaker_2"]
    assert load_totb(root, split="names:Glass*,!*_2").names == ["GlassBall_1"]
    classless = load_image_folder(write_sequence(tmp_path / "clip", 2, frame_dir="", flags=False, ext=".png"))
    with pytest.raises(ValueError, match=r"has none.*'names:Camo\*'"):
        classless.filter(get_split("classes:Beaker").accepts)
    with pytest.raises(ValueError, match="names no sequence"):
        get_split("names:")


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("1,2,nan,4", "NaN"),
        ("1,2,3", "expected 4 numbers"),
        ("1,2,-3,4", "negative width or height"),
        ("1,2,x,4", "not a number"),
    ],
)
def test_bad_groundtruth_line_names_file_and_line(tmp_path, line, message):
    seq = write_sequence(tmp_path / "Bulb" / "Bulb_1", 3, boxes=["1,2,3,4", line, "1,2,3,4"])
    with pytest.raises(DatasetError, match=message) as info:
        load_totb(tmp_path)
    assert info.value.path == seq / "groundtruth.txt" and info.value.line == 2
    assert "groundtruth.txt:2:" in str(info.value)


def test_skip_records_every_bad_sequence_with_its_reason(tmp_path):
    make_totb(tmp_path, classes=("Bulb",), per_class=1)
    write_sequence(tmp_path / "Bulb" / "Bulb_2", 3, boxes=["1,2,3,4", "1\t2\t3", "1,2,3,4"])
    missing = write_sequence(tmp_path / "Bulb" / "Bulb_3", 4)
    (missing / "img" / "00003.jpg").unlink()
    short = write_sequence(tmp_path / "Bulb" / "Bulb_4", 2, boxes=["1,2,3,4"] * 3, flags=False)
    corrupt = write_sequence(tmp_path / "Bulb" / "Bulb_5", 2)
    (corrupt / "img" / "00002.jpg").write_bytes(b"not a jpeg")
    (tmp_path / "Bulb" / "Bulb_6" / "img").mkdir(parents=True)  # frames folder, no groundtruth
    ds = load_totb(tmp_path, on_error="skip", check_frames=True)
    assert ds.names == ["Bulb_1"]
    reasons = {s.name: s.reason for s in ds.skipped}
    assert "groundtruth.txt:2: expected 4 numbers" in reasons["Bulb_2"]
    assert "frame number 3 is missing" in reasons["Bulb_3"]
    assert "3 boxes but only 2 frames" in reasons["Bulb_4"] and str(short) in reasons["Bulb_4"]
    assert "cannot decode frame" in reasons["Bulb_5"] and "00002.jpg" in reasons["Bulb_5"]
    assert "no ground-truth file" in reasons["Bulb_6"]
    summary = ds.summary()
    assert "skipped 5 sequence(s)" in summary and all(name in summary for name in reasons)
    with pytest.raises(DatasetError, match="frame number 3 is missing"):
        load_totb(tmp_path / "Bulb" / "Bulb_3", on_error="raise")


def test_flag_file_of_wrong_length_is_reported(tmp_path):
    seq = write_sequence(tmp_path / "Bulb_1", 3)
    (seq / "out_of_view.txt").write_text("0,0")
    with pytest.raises(DatasetError, match="2 per-frame values but the ground truth has 3 boxes"):
        load_totb(tmp_path)


def test_bad_attributes_are_reported(tmp_path):
    seq = write_sequence(tmp_path / "Bulb_1", 2)
    (seq / "attributes.txt").write_text("1,0,1\n")
    with pytest.raises(DatasetError, match="expected 12 comma-separated 0/1 values"):
        load_totb(tmp_path)


def test_lasot(tmp_path):
    seq = write_sequence(tmp_path / "airplane" / "airplane-7", 3, digits=8)
    (seq / "nlp.txt").write_text("white airplane landing\n")
    write_sequence(tmp_path / "bird" / "bird-1", 2, digits=8)
    ds = load_lasot(tmp_path)
    assert ds.names == ["airplane-7", "bird-1"]
    airplane = ds["airplane-7"]
    assert airplane.class_name == "airplane" and airplane.meta["nlp"] == "white airplane landing"
    np.testing.assert_array_equal(airplane.visible, [True, False, False])
    assert load_lasot(tmp_path, split="videos:7").names == ["airplane-7"]


def write_got10k_sequence(folder: Path, n: int, boxes: list[str] | None = None, labels: bool = True) -> None:
    write_sequence(folder, n, frame_dir="", digits=8, boxes=boxes, flags=False)
    if labels:
        (folder / "absence.label").write_text("\n".join("1" if i == 1 else "0" for i in range(n)) + "\n")
        (folder / "cover.label").write_text("\n".join("0" if i == 1 else "8" for i in range(n)) + "\n")
    (folder / "meta_info.ini").write_text(
        "[METAINFO]\nurl: https://example.invalid/video\nobject_class: zebra\nmotion_class: walking\n"
        "resolution: (32, 24)\n"
    )


def test_got10k(tmp_path):
    train = tmp_path / "train"
    write_got10k_sequence(train / "GOT-10k_Train_000002", 3)
    write_got10k_sequence(train / "GOT-10k_Train_000001", 2)
    (train / "list.txt").write_text("GOT-10k_Train_000001\nGOT-10k_Train_000002\n")
    ds = load_got10k(tmp_path, subset="train")
    assert ds.names == ["GOT-10k_Train_000001", "GOT-10k_Train_000002"]
    seq = ds["GOT-10k_Train_000002"]
    assert seq.class_name == "zebra" and seq.meta["meta_info"]["motion_class"] == "walking"
    np.testing.assert_array_equal(seq.absent, [False, True, False])
    np.testing.assert_array_equal(seq.meta["cover"], [8, 0, 8])
    assert seq.frames.paths[0].parent == train / "GOT-10k_Train_000002"
    test = tmp_path / "test"
    write_got10k_sequence(test / "GOT-10k_Test_000001", 5, boxes=["1,2,10,8"], labels=False)
    withheld = load_dataset("got10k", tmp_path, subset="test")["GOT-10k_Test_000001"]
    assert len(withheld) == 5 and withheld.gt_boxes.shape == (1, 4) and not withheld.has_full_groundtruth
    with pytest.raises(DatasetError, match="subset"):
        load_got10k(tmp_path, subset="val")


def test_image_folder_and_video(tmp_path):
    folder = write_sequence(tmp_path / "clip", 3, frame_dir="", flags=False, ext=".png")
    ds = load_image_folder(folder)
    assert ds.names == ["clip"] and len(ds[0]) == 3 and ds[0].frame(2).shape == (*SIZE, 3)

    video = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (SIZE[1], SIZE[0]))
    assert writer.isOpened(), "OpenCV cannot write MJPG here"
    for i in range(5):
        writer.write(frame_image(i))
    writer.release()
    (tmp_path / "walk.txt").write_text("\n".join(["1,2,10,8"] * 5) + "\n")
    seq = load_video(video)[0]
    assert seq.name == "walk" and len(seq) == 5
    frames = list(seq)
    assert len(frames) == 5 and frames[0].shape == (*SIZE, 3) and frames[0].dtype == np.uint8
    assert abs(int(frames[4][..., 0].mean()) - 120) <= 6 and abs(int(seq.frame(4)[..., 0].mean()) - 120) <= 6
    (tmp_path / "walk.txt").write_text("\n".join(["1,2,10,8"] * 6) + "\n")
    skipped = load_video(video, on_error="skip")
    assert len(skipped) == 0 and "6 boxes but the video has only 5" in skipped.skipped[0].reason


def test_parse_boxes_accepts_tabs_spaces_and_trailing_blank_lines(tmp_path):
    path = tmp_path / "gt.txt"
    path.write_text("1\t2\t3\t4\n5 6 7 8\n9,10,11,12\n\n")
    np.testing.assert_array_equal(parse_boxes(path), [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12]])
    path.write_text("1,2,3,4\n\n5,6,7,8\n")
    with pytest.raises(DatasetError, match="found 0"):
        parse_boxes(path)
