"""Property-based tests (hypothesis) of the OPE metrics and of the readers on malformed files."""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fusion_adapter.data import DataWarning, FrameReadError, load_image_folder, parse_boxes
from fusion_adapter.data.readers import parse_flags
from fusion_adapter.data.sequence import read_image
from fusion_adapter.errors import FusionAdapterError
from fusion_adapter.eval import CONVENTIONS, ope, read_results
from fusion_adapter.eval.metrics import iou_continuous, iou_pixel_inclusive
from tests.helpers import write_sequence

SETTINGS = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
IOU = {"pytracking": iou_pixel_inclusive, "got10k": iou_continuous, "lasot": iou_pixel_inclusive}


def int_boxes(n: int, *, low: int = 1, min_size: int = 1):
    """n integer x,y,w,h rows: positions in [low, 300], sizes in [min_size, 80]."""
    row = st.tuples(
        st.integers(low, 300), st.integers(low, 300), st.integers(min_size, 80), st.integers(min_size, 80)
    )
    return st.lists(row, min_size=n, max_size=n).map(lambda rows: np.array(rows, dtype=np.float64))


@st.composite
def sequences(draw, *, min_size: int = 1):
    """(gt, pred, visible) of one sequence with 2..30 frames."""
    n = draw(st.integers(2, 30))
    gt = draw(int_boxes(n))
    pred = draw(int_boxes(n, min_size=min_size))
    visible = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    return gt, pred, visible


# --- metrics ---------------------------------------------------------------------------------------------------


@SETTINGS
@given(data=sequences(), convention=st.sampled_from(CONVENTIONS))
def test_a_perfect_tracker_scores_full_marks(data, convention):
    """Predictions equal to the ground truth score PRE = NPRE = 100 and SUC = 100 * 20/21: success counts IoU
    strictly above each of the 21 thresholds (pytracking's rule), so the threshold 1.0 is never passed."""
    gt, _, _ = data
    result = ope(gt, gt, convention=convention)
    assert result.success_auc == pytest.approx(100 * 20 / 21)
    assert (result.success_curve[:-1] == 100).all() and result.success_curve[-1] == 0
    assert result.precision == 100 and result.norm_precision == 100


@SETTINGS
@given(
    data=sequences(min_size=0),
    offset=st.tuples(st.integers(-500, 500), st.integers(-500, 500)),
    convention=st.sampled_from(CONVENTIONS),
)
def test_shifting_boxes_and_ground_truth_together_changes_nothing(data, offset, convention):
    gt, pred, visible = data
    if convention == "lasot":  # its ground truth is usable only where x and y are > 0
        offset = (abs(offset[0]), abs(offset[1]))
    shift = np.array([offset[0], offset[1], 0, 0], dtype=np.float64)
    before = ope(pred, gt, valid=visible, convention=convention)
    after = ope(pred + shift, gt + shift, valid=visible, convention=convention)
    for curve in ("success_curve", "precision_curve", "norm_precision_curve"):
        np.testing.assert_array_equal(getattr(before, curve), getattr(after, curve))
    assert (before.success_auc, before.precision, before.norm_precision) == (
        after.success_auc, after.precision, after.norm_precision
    )  # fmt: skip


@SETTINGS
@given(data=sequences(), other=st.data(), convention=st.sampled_from(CONVENTIONS))
def test_success_is_monotone_in_the_iou(data, other, convention):
    """A tracker whose IoU is >= another's on every frame has a success curve (and AUC) >= the other's."""
    gt, first, visible = data
    second = other.draw(int_boxes(len(gt)))
    iou = IOU[convention]
    better_first = iou(first, gt) >= iou(second, gt)
    better = np.where(better_first[:, None], first, second)
    worse = np.where(better_first[:, None], second, first)
    high = ope(better, gt, valid=visible, convention=convention)
    low = ope(worse, gt, valid=visible, convention=convention)
    assert (high.success_curve >= low.success_curve).all()
    assert high.success_auc >= low.success_auc


# --- readers on malformed files --------------------------------------------------------------------------------

SEPARATORS = st.sampled_from([",", "\t", " ", ";", ", ", " ,\t"])
NUMBER_TEXT = st.one_of(
    st.integers(-10_000, 10_000).map(str),
    st.floats(allow_nan=True, allow_infinity=True, width=64).map(repr),
    st.sampled_from(["nan", "NaN", "inf", "-inf", "1e400", "-0", "", " ", "x", "0x10", "1,5", "--1", "١٢"]),
)


@st.composite
def malformed_line(draw) -> str:
    kind = draw(st.sampled_from(["text", "fields", "nan", "negative", "valid"]))
    separator = draw(SEPARATORS)
    if kind == "text":
        return draw(st.text(max_size=40))
    if kind == "fields":
        return separator.join(draw(st.lists(NUMBER_TEXT, min_size=0, max_size=7)))
    values = [str(draw(st.integers(-50, 50))) for _ in range(4)]
    if kind == "nan":
        values[draw(st.integers(0, 3))] = "nan"
    elif kind == "negative":
        values[draw(st.integers(2, 3))] = str(-draw(st.integers(1, 50)))
    return separator.join(values) + draw(st.sampled_from(["", ",", ",,", " ", "\t"]))


@st.composite
def malformed_file(draw) -> bytes:
    """Bytes of a ground-truth file: random lines, wrong field counts, NaN, negative sizes, BOM, binary, empty."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=64))
    lines = draw(st.lists(malformed_line(), min_size=0, max_size=9))
    newline = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    text = newline.join(lines) + draw(st.sampled_from(["", newline, newline * 3]))
    return (b"\xef\xbb\xbf" if draw(st.booleans()) else b"") + text.encode("utf-8", "surrogatepass")


@pytest.fixture(scope="module")
def sequence_folder(tmp_path_factory) -> Path:
    return write_sequence(tmp_path_factory.mktemp("property") / "clip", 6, frame_dir="", flags=False)


def only_project_errors(call, *args, **kwargs):
    """Run ``call``; any exception but a FusionAdapterError subclass fails the test."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DataWarning)
            return call(*args, **kwargs)
    except FusionAdapterError as exc:
        assert str(exc), "a project error must say what is wrong"
        return None


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(content=malformed_file())
def test_readers_raise_only_project_errors_on_malformed_ground_truth(sequence_folder, content):
    groundtruth = sequence_folder / "groundtruth.txt"
    groundtruth.write_bytes(content)
    boxes = only_project_errors(parse_boxes, groundtruth)
    dataset = only_project_errors(load_image_folder, sequence_folder)
    assert dataset is None or boxes is not None  # the folder loads only when its ground truth parses
    if boxes is not None:
        assert boxes.ndim == 2 and boxes.shape[1] == 4 and np.isfinite(boxes).all() and (boxes[:, 2:] >= 0).all()
    if dataset is not None:
        assert len(dataset) == 1 or dataset.skipped
    skipped = only_project_errors(load_image_folder, sequence_folder, on_error="skip")
    assert skipped is not None  # with on_error='skip' a bad sequence is recorded, never raised
    assert len(skipped) + len(skipped.skipped) == 1
    only_project_errors(read_results, groundtruth)
    only_project_errors(parse_flags, groundtruth, 6)


FINITE = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
SIZE = st.floats(0, 1e6, allow_nan=False, allow_infinity=False)


def number(value: float, as_int: bool) -> str:
    return str(int(value)) if as_int and value.is_integer() else repr(value)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    boxes=st.lists(st.tuples(FINITE, FINITE, SIZE, SIZE), min_size=1, max_size=6),
    separator=SEPARATORS,
    trailing=st.sampled_from(["", ",", "\t", " "]),
    bom=st.booleans(),
    newline=st.sampled_from(["\n", "\r\n"]),
    as_int=st.booleans(),
)
def test_valid_lines_parse_to_the_right_boxes(sequence_folder, boxes, separator, trailing, bom, newline, as_int):
    lines = [separator.join(number(v, as_int) for v in box) + trailing for box in boxes]
    path = sequence_folder / "boxes.txt"
    path.write_bytes((b"\xef\xbb\xbf" if bom else b"") + (newline.join(lines) + newline * 2).encode())
    np.testing.assert_array_equal(parse_boxes(path), np.array(boxes, dtype=np.float64))


# --- frames ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def jpegs() -> list[bytes]:
    image = np.random.default_rng(1).integers(0, 255, (64, 80, 3), dtype=np.uint8)
    encoded = [cv2.imencode(".jpg", image, flags)[1].tobytes() for flags in ([], [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])]
    return encoded


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.integers(0, 1), cut=st.floats(0.0, 1.0, exclude_max=True))
def test_a_cut_jpeg_never_decodes(tmp_path_factory, jpegs, which, cut):
    """Every strict prefix of a JPEG file is refused with FrameReadError, never decoded with a grey bottom."""
    data = jpegs[which]
    path = tmp_path_factory.getbasetemp() / "cut.jpg"
    path.write_bytes(data[: int(len(data) * cut)])
    with pytest.raises(FrameReadError, match="cut.jpg"):
        read_image(path)
