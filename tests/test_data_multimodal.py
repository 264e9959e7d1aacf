"""RGB-D / RGB-T readers (DepthTrack, VOT-RGBD, LasHeR, RGBT234) on tiny sequences written into tmp_path."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion_adapter.data import (
    DatasetError,
    DataWarning,
    DepthPreprocessing,
    FrameReadError,
    ThermalPreprocessing,
    aux_channels,
    dataset_kinds,
    load_dataset,
    load_depthtrack,
    load_lasher,
    load_rgbt234,
    load_vot_rgbd,
    prepare_depth,
)
from fusion_adapter.data.multimodal import StackedFrames
from fusion_adapter.errors import FusionAdapterError

H, W = 12, 16


def colour(index: int) -> np.ndarray:
    """A BGR frame whose red channel encodes the index (survives JPEG)."""
    image = np.zeros((H, W, 3), np.uint8)
    image[..., 2] = 40 + 20 * index
    return image


def depth_mm(index: int) -> np.ndarray:
    """Depth in mm: a hole in the top-left corner, a near square on a far plane that moves with the index."""
    depth = np.full((H, W), 3000 + 100 * index, np.uint16)
    depth[4:8, 4:8] = 1000
    depth[0, 0] = 0
    return depth


def write_rgbd(
    folder: Path,
    n: int = 3,
    *,
    boxes: list[str] | None = None,
    colour_dir: str = "color",
    depth_dir: str = "depth",
    digits: int = 8,
) -> Path:
    """A DepthTrack-layout sequence of n frames (colour JPEG, 16-bit depth PNG, groundtruth.txt)."""
    (folder / colour_dir).mkdir(parents=True)
    (folder / depth_dir).mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(folder / colour_dir / f"{i + 1:0{digits}d}.jpg"), colour(i))
        cv2.imwrite(str(folder / depth_dir / f"{i + 1:0{digits}d}.png"), depth_mm(i))
    lines = boxes if boxes is not None else [f"{2 + i},3,6,5" for i in range(n)]
    (folder / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return folder


def write_rgbt(folder: Path, n: int, names: tuple[str, str], first: int, gt_files: dict[str, list[str]]) -> Path:
    """An RGB-T sequence: visible/ and infrared/ JPEGs named by ``names`` patterns, and its ground-truth files."""
    (folder / "visible").mkdir(parents=True)
    (folder / "infrared").mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(folder / "visible" / names[0].format(i + first)), colour(i))
        cv2.imwrite(str(folder / "infrared" / names[1].format(i + first)), np.full((H, W), 100 + 30 * i, np.uint8))
    for name, lines in gt_files.items():
        (folder / name).write_text("\n".join(lines) + "\n")
    return folder


# --- depth preprocessing, by hand ---------------------------------------------------------------------------

HAND = np.array([[0, 1000, 2000], [3000, 4000, 20000]], np.uint16)  # valid median 3000


def test_default_clip_at_three_medians_then_per_frame_normalisation():
    # clip = min(3 x 3000, 10000) = 9000 -> 1000 2000 3000 4000 9000; lo 1000, hi 9000:
    # 1 + rint(254 x (0, 1/8, 2/8, 3/8, 1)) = 1 + (0, 32, 64, 95, 254); the hole stays 0
    out = prepare_depth(HAND)
    assert out.shape == (2, 3, 1) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[..., 0], [[0, 1, 33], [65, 96, 255]])


def test_clip_without_normalisation_and_given_clip():
    # 1 + rint(254 d / 9000): 1000 -> 28.2, 2000 -> 56.4, 3000 -> 84.7, 4000 -> 112.9, 9000 -> 254
    out = prepare_depth(HAND, DepthPreprocessing(normalise=False))
    np.testing.assert_array_equal(out[..., 0], [[0, 29, 57], [86, 114, 255]])
    # clip_mm=2500: 1000 -> 1 + rint(101.6), 2000 -> 1 + rint(203.2), the rest clipped to 255
    out = prepare_depth(HAND, DepthPreprocessing(clip_mm=2500, normalise=False))
    np.testing.assert_array_equal(out[..., 0], [[0, 103, 204], [255, 255, 255]])
    # max_mm caps the median rule: min(9000, 4500) = 4500; 4000 -> 1 + rint(225.8)
    out = prepare_depth(HAND, DepthPreprocessing(max_mm=4500, normalise=False))
    np.testing.assert_array_equal(out[..., 0], [[0, 57, 114], [170, 227, 255]])


def test_flat_frames_and_holes():
    flat = np.array([[0, 1500], [1500, 1500]], np.uint16)
    np.testing.assert_array_equal(prepare_depth(flat)[..., 0], [[0, 255], [255, 255]])
    np.testing.assert_array_equal(prepare_depth(np.zeros((2, 2), np.uint16)), np.zeros((2, 2, 1), np.uint8))
    floats = np.array([[np.nan, 1000.0], [-5.0, 2000.0]])  # NaN and negative values are holes too
    np.testing.assert_array_equal(prepare_depth(floats)[..., 0], [[0, 1], [0, 255]])


def test_jet_form_colours_valid_depth_and_keeps_holes_black():
    out = prepare_depth(HAND, DepthPreprocessing(form="jet"))
    assert out.shape == (2, 3, 3) and out.dtype == np.uint8
    grey = prepare_depth(HAND)
    expected = cv2.cvtColor(cv2.applyColorMap(grey[..., 0], cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(out[0, 0], [0, 0, 0])
    np.testing.assert_array_equal(out.reshape(-1, 3)[1:], expected.reshape(-1, 3)[1:])
    assert (out.reshape(-1, 3)[1:].max(axis=1) > 0).all()
    assert out[0, 1, 2] > out[0, 1, 0] and out[1, 2, 0] > out[1, 2, 2]  # near is blue, far is red (RGB order)


def test_preprocessing_options_are_checked_and_json_ready():
    options = DepthPreprocessing(clip_mm=4000, form="jet")
    record = json.loads(json.dumps(options.to_dict()))
    assert record == {"clip_mm": 4000.0, "max_mm": 10000.0, "normalise": True, "form": "jet"}
    assert DepthPreprocessing(**record) == options and options.channels == 3
    assert ThermalPreprocessing("rgb").to_dict() == {"form": "rgb", "range": None}
    fixed = ThermalPreprocessing(range=[1000, 4000])
    assert json.loads(json.dumps(fixed.to_dict())) == {"form": "gray", "range": [1000.0, 4000.0]}
    assert ThermalPreprocessing(**fixed.to_dict()) == fixed
    for bad, match in [
        ({"clip_mm": -1}, "clip_mm must be a positive"),
        ({"max_mm": float("inf")}, "max_mm must be a positive"),
        ({"form": "hsv"}, "form must be 'gray' or 'jet'"),
        ({"normalise": "yes"}, "normalise must be True or False"),
    ]:
        with pytest.raises(FusionAdapterError, match=match):
            DepthPreprocessing(**bad)
    with pytest.raises(FusionAdapterError, match="form must be 'gray' or 'rgb'"):
        ThermalPreprocessing("jet")
    for bad in [(4000, 1000), (1, 2, 3), ("lo", "hi"), (-1, 10), 5]:
        with pytest.raises(FusionAdapterError, match="range must be two raw values 0 <= lo < hi"):
            ThermalPreprocessing(range=bad)
    with pytest.raises(FusionAdapterError, match="8-bit depth has lost its scale"):
        prepare_depth(np.ones((2, 2), np.uint8))
    with pytest.raises(FusionAdapterError, match="one H x W depth channel"):
        prepare_depth(np.ones((2, 2, 3), np.uint16))


# --- DepthTrack and VOT-RGBD ----------------------------------------------------------------------------------


def test_depthtrack_stacks_rgb_and_prepared_depth_with_nan_rows(tmp_path):
    write_rgbd(tmp_path / "bag01_indoor", boxes=["2,3,6,5", "nan,nan,nan,nan", "4,3,6,5"])
    write_rgbd(tmp_path / "cup02_indoor", n=2)
    ds = load_depthtrack(tmp_path)
    assert ds.names == ["bag01_indoor", "cup02_indoor"] and ds.name == "depthtrack"
    seq = ds["bag01_indoor"]
    assert len(seq) == 3 and seq.dataset == "depthtrack" and isinstance(seq.frames, StackedFrames)
    np.testing.assert_array_equal(seq.absent, [False, True, False])
    assert np.isnan(seq.gt_boxes[1]).all() and seq.init_box == (2.0, 3.0, 6.0, 5.0)
    np.testing.assert_array_equal(seq.invalid, [False, True, False])
    frame = seq.frame(2)
    assert frame.shape == (H, W, 4) and frame.dtype == np.uint8
    assert abs(int(frame[..., 0].mean()) - 80) <= 3 and frame[..., 1:3].max() <= 3  # RGB order
    np.testing.assert_array_equal(frame[..., 3:], prepare_depth(depth_mm(2)))
    assert frame[0, 0, 3] == 0 and frame[5, 5, 3] == 1 and frame[0, 5, 3] == 255
    assert len(list(seq)) == 3
    assert seq.meta["aux"] == {
        "modality": "depth",
        "channels": 1,
        "preprocessing": {"clip_mm": None, "max_mm": 10000.0, "normalise": True, "form": "gray"},
    }
    json.dumps(seq.meta["aux"])
    assert aux_channels(seq) == 1


def test_depth_options_as_a_mapping_give_jet_frames(tmp_path):
    write_rgbd(tmp_path, n=2)
    (tmp_path / "mask").mkdir()  # the synthetic RGB-D renderer writes masks beside the frames
    for i in range(2):
        cv2.imwrite(str(tmp_path / "mask" / f"{i + 1:08d}.png"), np.full((H, W), 255, np.uint8))
    seq = load_depthtrack(tmp_path, depth={"form": "jet", "clip_mm": 5000})[0]  # root is the sequence itself
    assert seq.mask(1).shape == (H, W)
    assert seq.frame(1).shape == (H, W, 6) and aux_channels(seq) == 3
    np.testing.assert_array_equal(seq.frame(1)[0, 0, 3:], [0, 0, 0])
    assert seq.meta["aux"]["preprocessing"]["clip_mm"] == 5000.0
    with pytest.raises(FusionAdapterError, match=r"unknown depth options \['clip'\]; use clip_mm, form"):
        load_depthtrack(tmp_path, depth={"clip": 5000})


def test_vot_rgbd_follows_sequence_file_channels_and_list_order(tmp_path):
    root = tmp_path / "workspace" / "sequences"
    for name in ("box", "apple"):
        seq_dir = write_rgbd(root / name, n=2, colour_dir="rgb", depth_dir="d", digits=5)
        (seq_dir / "sequence").write_text("channels.color=rgb/%05d.jpg\nchannels.depth=d/%05d.png\nfps=30\n")
    (root / "list.txt").write_text("box\napple\n")
    ds = load_vot_rgbd(tmp_path / "workspace")
    assert ds.names == ["box", "apple"] and ds.name == "vot-rgbd"
    assert ds["box"].frames.aux_paths[1].name == "00002.png" and ds["box"].frame(0).shape == (H, W, 4)
    (root / "box" / "sequence").write_text("channels.color=rgb/frame.jpg\nchannels.depth=d/%05d.png\n")
    with pytest.raises(DatasetError, match=r"sequence:1: channel pattern 'rgb/frame.jpg' needs one frame-number"):
        load_vot_rgbd(root)
    (root / "list.txt").write_text("box\nmissing\n")
    ds = load_vot_rgbd(root, on_error="skip")
    assert ds.names == [] and "listed in list.txt but there is no such folder" in ds.skipped[1].reason


def test_vot_channels_need_every_depth_frame(tmp_path):
    seq_dir = write_rgbd(tmp_path / "box", n=3)
    (seq_dir / "sequence").write_text("channels.color=color/%08d.jpg\nchannels.depth=depth/%08d.png\n")
    (seq_dir / "depth" / "00000002.png").unlink()
    with pytest.raises(
        DatasetError,
        match=r"00000002.jpg: sequence box, frame 1: .* no depth frame numbered 2 in channels.depth=depth/%08d.png",
    ):
        load_vot_rgbd(tmp_path)


# --- LasHeR and RGBT234 ---------------------------------------------------------------------------------------


def test_lasher_pairs_visible_and_infrared_frames_from_zero(tmp_path):
    write_rgbt(tmp_path / "2whitegirl", 3, ("v{:06d}.jpg", "i{:06d}.jpg"), 0, {"init.txt": ["1,2,5,4"] * 3})
    ds = load_lasher(tmp_path)
    seq = ds["2whitegirl"]
    assert ds.name == "lasher" and len(seq) == 3 and not seq.absent.any()
    frame = seq.frame(2)
    assert frame.shape == (H, W, 4) and abs(int(frame[..., 0].mean()) - 80) <= 3
    assert abs(int(frame[..., 3].mean()) - 160) <= 2
    assert seq.meta["aux"] == {
        "modality": "thermal",
        "channels": 1,
        "preprocessing": {"form": "gray", "range": None},
        "bit_depth": 8,
    }
    rgb = load_lasher(tmp_path, thermal={"form": "rgb"})["2whitegirl"].frame(1)
    assert rgb.shape == (H, W, 6) and np.abs(rgb[..., 3:].astype(int) - 130).max() <= 2
    assert "gt_aux" not in seq.meta


def test_rgbt234_keeps_the_infrared_ground_truth(tmp_path):
    gts = {"visible.txt": ["1,2,5,4", "2,2,5,4"], "infrared.txt": ["0,1,5,4", "nan,nan,nan,nan"]}
    write_rgbt(tmp_path / "afterrain", 2, ("{:05d}v.jpg", "{:05d}i.jpg"), 1, gts)
    seq = load_rgbt234(tmp_path, thermal=ThermalPreprocessing("rgb"))["afterrain"]
    assert seq.dataset == "rgbt234" and seq.frame(0).shape == (H, W, 6) and aux_channels(seq) == 3
    np.testing.assert_array_equal(seq.gt_boxes, [[1, 2, 5, 4], [2, 2, 5, 4]])
    assert seq.meta["gt_aux"].shape == (2, 4) and np.isnan(seq.meta["gt_aux"][1]).all()
    np.testing.assert_array_equal(seq.meta["gt_aux"][0], [0, 1, 5, 4])
    (tmp_path / "afterrain" / "infrared.txt").write_text("0,1,5,4\n")
    with pytest.raises(DatasetError, match="infrared.txt: has 1 boxes but visible.txt has 2; the two ground truths"):
        load_rgbt234(tmp_path)
    (tmp_path / "afterrain" / "infrared.txt").unlink()
    with pytest.raises(DatasetError, match="no infrared ground truth infrared.txt"):
        load_rgbt234(tmp_path)


# --- bad input ------------------------------------------------------------------------------------------------


def test_missing_depth_frame_is_a_load_error_that_skip_records(tmp_path):
    write_rgbd(tmp_path / "good", n=2)
    write_rgbd(tmp_path / "holey", n=3)
    (tmp_path / "holey" / "depth" / "00000002.png").unlink()
    with pytest.raises(DatasetError) as caught:
        load_depthtrack(tmp_path)
    message = str(caught.value)
    assert message.startswith(str(tmp_path / "holey" / "color" / "00000002.jpg"))
    assert "sequence holey, frame 1: this colour frame has no depth frame numbered 2 in depth/" in message
    assert "restore the missing depth files" in message and "on_error='skip'" in message
    ds = load_depthtrack(tmp_path, on_error="skip")
    assert ds.names == ["good"] and ds.skipped[0].name == "holey" and "no depth frame" in ds.skipped[0].reason
    with pytest.raises(FusionAdapterError, match="on_error must be 'raise' or 'skip'"):
        load_depthtrack(tmp_path, on_error="ignore")


def test_missing_infrared_frame_and_folder(tmp_path):
    write_rgbt(tmp_path / "seq", 2, ("v{:06d}.jpg", "i{:06d}.jpg"), 0, {"init.txt": ["1,2,5,4"] * 2})
    (tmp_path / "seq" / "infrared" / "i000001.jpg").unlink()
    with pytest.raises(DatasetError, match="v000001.jpg: sequence seq, frame 1: this colour frame has no infrared"):
        load_lasher(tmp_path)
    (tmp_path / "seq" / "infrared" / "i000000.jpg").unlink()
    (tmp_path / "seq" / "infrared").rmdir()
    with pytest.raises(DatasetError, match="sequence seq: no infrared folder infrared/"):
        load_lasher(tmp_path)


def test_sensors_of_different_sizes_fail_when_read(tmp_path):
    seq_dir = write_rgbd(tmp_path / "shifted", n=2)
    cv2.imwrite(str(seq_dir / "depth" / "00000002.png"), np.full((H, W + 4), 2000, np.uint16))
    seq = load_depthtrack(tmp_path)["shifted"]
    assert seq.frame(0).shape == (H, W, 4)
    with pytest.raises(FrameReadError) as caught:
        seq.frame(1)
    message = str(caught.value)
    assert "frame 1 of sequence shifted: the colour frame 00000002.jpg is 16x12 but the depth frame" in message
    assert "00000002.png is 20x12" in message and "register or resize the depth frames" in message
    ds = load_depthtrack(tmp_path, on_error="skip", check_frames=True)
    assert len(ds) == 0 and "is 20x12" in ds.skipped[0].reason


def test_eight_bit_and_colourised_depth_fail_when_read(tmp_path):
    seq_dir = write_rgbd(tmp_path / "bytes", n=2)
    cv2.imwrite(str(seq_dir / "depth" / "00000001.png"), np.full((H, W), 20, np.uint8))
    cv2.imwrite(str(seq_dir / "depth" / "00000002.png"), np.full((H, W, 3), 20, np.uint8))
    seq = load_depthtrack(tmp_path)["bytes"]
    with pytest.raises(FrameReadError) as caught:
        seq.frame(0)
    message = str(caught.value)
    assert message.startswith("depth frame 0 of sequence bytes (") and "00000001.png) is 8-bit (uint8)" in message
    assert "where 16-bit millimetres are expected" in message and "use the dataset's original 16-bit PNGs" in message
    with pytest.raises(FrameReadError, match=r"depth frame 1 of sequence bytes \(.*\) has 3 channels; .*raw depth"):
        seq.frame(1)
    with pytest.raises(FrameReadError, match="8-bit"):
        load_depthtrack(tmp_path, check_frames=True)


def test_bad_ground_truth_and_undecodable_frames(tmp_path):
    write_rgbd(tmp_path / "a", n=2, boxes=["nan,nan,nan,nan", "1,1,4,4"])
    with pytest.raises(DatasetError, match=r"groundtruth.txt:1: the first frame's row is NaN \(target absent\)"):
        load_depthtrack(tmp_path)
    (tmp_path / "a" / "groundtruth.txt").write_text("1,1,4,4\n1,nan,4,4\n")
    with pytest.raises(DatasetError, match="groundtruth.txt:2: NaN in part of '1,nan,4,4'; an absent target is a row"):
        load_depthtrack(tmp_path)
    (tmp_path / "a" / "groundtruth.txt").write_text("1,1,4,4\n1,1,4,4\n1,1,4,4\n")
    with pytest.raises(DatasetError, match="3 boxes but only 2 frames"):
        load_depthtrack(tmp_path)
    (tmp_path / "a" / "groundtruth.txt").write_text("1,1,4,4\n1,1,4,4\n")
    (tmp_path / "a" / "depth" / "00000002.png").write_bytes(b"not a png")
    with pytest.raises(FrameReadError, match="cannot decode depth frame 1 of sequence a"):
        load_depthtrack(tmp_path)["a"].frame(1)
    (tmp_path / "a" / "groundtruth.txt").unlink()
    with pytest.raises(DatasetError, match="sequence a: no ground-truth file groundtruth.txt"):
        load_depthtrack(tmp_path)
    with pytest.raises(DatasetError, match="no depthtrack sequences found"):
        load_depthtrack(tmp_path / "a" / "depth")


def test_frames_after_the_last_box_are_left_out_with_a_warning(tmp_path):
    write_rgbd(tmp_path / "long", n=3, boxes=["1,1,4,4", "2,1,4,4"])
    with pytest.warns(DataWarning, match="sequence long: 1 frame"):
        seq = load_depthtrack(tmp_path)["long"]
    assert len(seq) == 2 and seq.meta["unannotated_frames"] == 1 and len(seq.frames.aux_paths) == 2
    (tmp_path / "list.txt").write_text("\n")
    with pytest.raises(DatasetError, match="list.txt: the sequence list is empty"):
        load_depthtrack(tmp_path)


# --- infrared as the sensor recorded it ------------------------------------------------------------------------

RAW = np.array([[1000, 1500], [3815, 2000]], np.uint16)  # sensor counts; the raw maximum is 3815


def write_raw_rgbt(folder: Path, frames: list[np.ndarray], suffix: str = ".png") -> Path:
    """A LasHeR-layout sequence whose infrared files hold the given raw arrays (16-bit PNGs by default)."""
    (folder / "visible").mkdir(parents=True)
    (folder / "infrared").mkdir()
    for i, raw in enumerate(frames):
        cv2.imwrite(str(folder / "visible" / f"v{i:06d}.jpg"), np.zeros(raw.shape[:2] + (3,), np.uint8))
        cv2.imwrite(str(folder / "infrared" / f"i{i:06d}{suffix}"), raw)
    (folder / "init.txt").write_text("\n".join(["0,0,1,1"] * len(frames)) + "\n")
    return folder


def test_sixteen_bit_infrared_is_read_at_full_depth_and_scaled_as_stated(tmp_path):
    write_raw_rgbt(tmp_path / "raw", [RAW, RAW // 2])
    seq = load_lasher(tmp_path)["raw"]
    assert seq.meta["aux"]["bit_depth"] == 16 and seq.meta["aux"]["preprocessing"] == {"form": "gray", "range": None}
    # per frame: lo..hi -> round(255 (v - lo) / (hi - lo)); (1000, 1500, 3815, 2000) over 1000..3815
    np.testing.assert_array_equal(seq.frame(0)[..., 3], [[0, 45], [255, 91]])
    np.testing.assert_array_equal(seq.frame(1)[..., 3], [[0, 45], [255, 91]])  # half the counts, the same picture
    fixed = load_lasher(tmp_path, thermal={"range": (1000, 3000)})["raw"]
    np.testing.assert_array_equal(fixed.frame(0)[..., 3], [[0, 64], [255, 128]])  # one scale for every frame ...
    np.testing.assert_array_equal(fixed.frame(1)[..., 3], [[0, 0], [116, 0]])  # ... 500, 750, 1907, 1000
    rgb = load_lasher(tmp_path, thermal={"form": "rgb"})["raw"].frame(0)
    assert rgb.shape == (2, 2, 6) and (rgb[..., 3:] == rgb[..., 3:4]).all()


def test_eight_bit_infrared_is_kept_as_stored_unless_a_range_is_given(tmp_path):
    write_raw_rgbt(tmp_path / "bytes", [np.array([[10, 20], [200, 30]], np.uint8)])
    seq = load_lasher(tmp_path)["bytes"]
    assert seq.meta["aux"]["bit_depth"] == 8
    np.testing.assert_array_equal(seq.frame(0)[..., 3], [[10, 20], [200, 30]])
    np.testing.assert_array_equal(
        load_lasher(tmp_path, thermal={"range": (10, 30)})["bytes"].frame(0)[..., 3], [[0, 128], [255, 255]]
    )


def test_infrared_of_another_bit_depth_is_refused_and_one_sequence_keeps_one_depth(tmp_path):
    folder = write_raw_rgbt(tmp_path / "floats", [RAW.astype(np.float32)], suffix=".tiff")
    with pytest.raises(
        FrameReadError,
        match=r"infrared frame 0 of sequence floats .*holds float32 values; infrared "
        r"frames are read as 8- or 16-bit images .*convert the files to 8- or 16",
    ):
        load_lasher(tmp_path)
    assert load_lasher(tmp_path, on_error="skip").skipped[0].name == "floats"
    (folder / "infrared" / "i000000.tiff").unlink()
    cv2.imwrite(str(folder / "infrared" / "i000000.png"), RAW)
    write_raw_rgbt(tmp_path / "mixed", [RAW, np.ones((2, 2), np.uint8)])
    mixed = load_lasher(tmp_path)["mixed"]
    with pytest.raises(FrameReadError, match="i000001.png is 8-bit but the sequence's first infrared frame is 16-bit"):
        mixed.frame(1)


def test_a_memory_image_and_a_buffer_are_prepared_like_a_file(tmp_path):
    options = ThermalPreprocessing()
    path = tmp_path / "ir.png"
    cv2.imwrite(str(path), RAW)
    from_file = options.read_file(path, "frame 0")
    np.testing.assert_array_equal(options.prepare(RAW, "memory image"), from_file)
    np.testing.assert_array_equal(options.prepare(options.decode(path.read_bytes(), "buffer"), "buffer"), from_file)
    with pytest.raises(FrameReadError, match="cannot decode infrared buffer"):
        options.decode(b"not an image", "buffer")


def test_extra_partner_frames_are_reported_not_ignored(tmp_path):
    write_rgbt(tmp_path / "seq", 3, ("v{:06d}.jpg", "i{:06d}.jpg"), 0, {"init.txt": ["1,2,5,4"] * 2})
    (tmp_path / "seq" / "visible" / "v000002.jpg").unlink()  # the infrared frame 2 has no colour frame now
    with pytest.warns(
        DataWarning,
        match=r"sequence seq: 1 infrared frame\(s\) have no colour frame of the same "
        r"number and are not used \(infrared/i000002.jpg\)",
    ):
        ds = load_lasher(tmp_path)
    assert ds["seq"].meta["unpaired_frames"] == ["infrared/i000002.jpg"] and len(ds["seq"]) == 2
    assert "not used: second-sensor frames without a colour frame in 1 sequence(s):\n  seq: infrared/i000002.jpg" in (
        ds.summary()
    )
    write_rgbd(tmp_path / "rgbd" / "box", n=2)
    cv2.imwrite(str(tmp_path / "rgbd" / "box" / "depth" / "00000007.png"), depth_mm(0))
    with pytest.warns(DataWarning, match=r"sequence box: 1 depth frame\(s\) .*\(depth/00000007.png\)"):
        load_depthtrack(tmp_path / "rgbd")
    channels = "channels.color=color/%08d.jpg\nchannels.depth=depth/%08d.png\n"
    (tmp_path / "rgbd" / "box" / "sequence").write_text(channels)
    with pytest.warns(DataWarning, match="depth/00000007.png"):
        load_vot_rgbd(tmp_path / "rgbd")


def test_an_infrared_offset_in_the_sequence_registers_the_frames(tmp_path):
    ramp = np.arange(4 * 6, dtype=np.uint8).reshape(4, 6) * 10
    folder = write_raw_rgbt(tmp_path / "rig", [ramp])
    (folder / "infrared_offset.txt").write_text("2,-1\n")
    seq = load_lasher(tmp_path)["rig"]
    assert seq.meta["aux"]["offset_px"] == [2, -1]
    registered = seq.frame(0)[..., 3]
    np.testing.assert_array_equal(registered[1:, :4], ramp[:3, 2:])  # colour (x, y) <- infrared (x + 2, y - 1)
    np.testing.assert_array_equal(registered[0, :4], ramp[0, 2:])  # the uncovered row repeats the edge
    np.testing.assert_array_equal(registered[1:, 4:], np.repeat(ramp[:3, 5:], 2, axis=1))
    for bad in ("1.5,0", "1", "a,b", "1,2\n3,4"):
        (folder / "infrared_offset.txt").write_text(bad + "\n")
        with pytest.raises(DatasetError, match="infrared_offset.txt:1: an infrared offset is one line of two whole"):
            load_lasher(tmp_path)


# --- registration ---------------------------------------------------------------------------------------------


def test_load_dataset_kinds_and_splits(tmp_path):
    assert {"depthtrack", "vot-rgbd", "lasher", "rgbt234"} <= set(dataset_kinds())
    write_rgbd(tmp_path / "rgbd" / "toy_1", n=2)
    write_rgbd(tmp_path / "rgbd" / "toy_2", n=2)
    write_rgbt(tmp_path / "lasher" / "s", 2, ("v{:06d}.jpg", "i{:06d}.jpg"), 0, {"init.txt": ["1,2,5,4"] * 2})
    gts = {"visible.txt": ["1,2,5,4"] * 2, "infrared.txt": ["1,2,5,4"] * 2}
    write_rgbt(tmp_path / "rgbt" / "s", 2, ("{:05d}v.jpg", "{:05d}i.jpg"), 1, gts)
    assert load_dataset("depthtrack", tmp_path / "rgbd", depth={"form": "jet"})[0].frame(0).shape == (H, W, 6)
    assert load_dataset("vot-rgbd", tmp_path / "rgbd").names == ["toy_1", "toy_2"]
    assert load_dataset("vot-rgbd", tmp_path / "rgbd", split="videos:2").names == ["toy_2"]
    assert load_dataset("lasher", tmp_path / "lasher")[0].frame(1).shape == (H, W, 4)
    assert "gt_aux" in load_dataset("rgbt234", tmp_path / "rgbt")[0].meta


def test_a_registered_reader_is_listed_loaded_and_trains_side_branches(tmp_path, capsys):
    """A user's own dataset kind joins the built-in ones: listed, opened by load_dataset, read by train-side."""
    from fusion_adapter.cli import main
    from fusion_adapter.data import register_dataset
    from fusion_adapter.data.readers import DATASET_KINDS, load_totb

    calls = []

    @register_dataset("my-lab")
    def load_my_lab(root, *, split=None, on_error="raise"):
        calls.append(Path(root))
        return load_totb(Path(root) / "sequences", split=split, on_error=on_error)

    try:
        assert "my-lab" in dataset_kinds("my-*")
        for name in ("GlassCup_1", "Beaker_1"):
            write_rgbd(tmp_path / "sequences" / name, n=2)
            (tmp_path / "sequences" / name / "mask").mkdir()
            for i in range(2):
                cv2.imwrite(
                    str(tmp_path / "sequences" / name / "mask" / f"{i + 1:08d}.png"), np.full((H, W), 255, np.uint8)
                )
        assert load_dataset("my-lab", tmp_path).names == ["Beaker_1", "GlassCup_1"] and calls == [tmp_path]
        with pytest.raises(TypeError, match="dataset kind 'my-lab' takes no option 'depth'; its options: root, split"):
            load_dataset("my-lab", tmp_path, depth={"form": "jet"})
        assert register_dataset("my-lab", load_my_lab) is load_my_lab  # the same reader again is no conflict
        with pytest.raises(FusionAdapterError, match="'my-lab' is already registered; pass override=True"):
            register_dataset("my-lab", load_totb)
        with pytest.raises(TypeError, match="expected a reader"):
            register_dataset("not-a-reader", "load_totb")
        assert main(["list", "my-*"]) == 0 and "dataset kinds: my-lab" in capsys.readouterr().out
        run = tmp_path / "run"
        args = ["train-side", "--data", str(tmp_path), "--kind", "my-lab", "--out", str(run), "--size", "32"]
        assert main([*args, "--epochs", "1", "--batch-size", "2", "--json", "--no-progress"]) == 0
        assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["train_frames"] == 2 and len(calls) == 2
    finally:
        DATASET_KINDS.unregister("my-lab")
    assert "my-lab" not in dataset_kinds()
