"""evaluate(), the attribute table, reports and the ``fusion-adapter eval`` command."""

from __future__ import annotations

import argparse
import math
import subprocess
import sys

import cv2
import pytest

from fusion_adapter.data import load_totb
from fusion_adapter.eval import attribute_table, evaluate, summary_table, write_report, write_results
from fusion_adapter.eval import cli as eval_cli
from tests.helpers import make_totb

PERFECT = 100 * 2 * 20 / (4 * 21)  # 4 frames, 2 absent (failures), 2 perfect (20 of 21 thresholds)
POOR = 100 * 1 * 20 / (4 * 21)  # only the first frame (forced to the ground truth) succeeds


@pytest.fixture()
def setup(tmp_path):
    dataset = load_totb(make_totb(tmp_path / "totb", classes=("Beaker", "Bulb"), per_class=2, n=4))
    oracle, half = tmp_path / "oracle", tmp_path / "half"
    for seq in dataset:
        write_results(oracle, seq.name, seq.gt_boxes, [0.01] * len(seq))
        boxes = seq.gt_boxes.copy()
        if seq.class_name == "Bulb":
            boxes[1:] = [300, 300, 5, 5]
        write_results(half, seq.name, boxes, [0.01] * len(seq))
    return dataset, oracle, half, tmp_path


def test_evaluate_overall_and_per_attribute(setup):
    dataset, oracle, half, _ = setup
    evaluation = evaluate(dataset, {"oracle": oracle, "half": half})
    assert evaluation.sequences == dataset.names
    assert evaluation["oracle"].overall.success_auc == pytest.approx(PERFECT)
    assert evaluation["oracle"].overall.precision == 50 and evaluation["oracle"].overall.norm_precision == 50
    assert evaluation["half"].overall.success_auc == pytest.approx((PERFECT + POOR) / 2)
    # attributes: Beaker_1 and Bulb_1 have {IV, POC}; Beaker_2 and Bulb_2 {IV, DEF}
    assert evaluation.attribute_counts["IV"] == 4 and evaluation.attribute_counts["POC"] == 2
    assert evaluation["half"].per_attribute["POC"].success_auc == pytest.approx((PERFECT + POOR) / 2)
    assert evaluation["half"].per_attribute["ARC"] is None
    assert evaluation["half"].per_sequence["Bulb_2"].success_auc == pytest.approx(POOR)
    table = attribute_table(evaluation)
    assert table.columns[:4] == ("Tracker", "All (4)", "IV (4)", "POC (2)")
    row = dict(zip(table.columns, table.rows[1]))
    assert row["POC (2)"] == pytest.approx((PERFECT + POOR) / 2) and math.isnan(row["ARC (0)"])
    assert "| half |" in table.to_markdown() and "| - |" in table.to_markdown()
    csv_lines = table.to_csv().splitlines()
    assert csv_lines[0].startswith("Tracker,All (4),IV (4)") and csv_lines[2].endswith(",")
    text = summary_table(evaluation).to_text()
    assert "oracle" in text and f"{PERFECT:.1f}" in text


def test_other_conventions_and_exclusion(setup):
    dataset, oracle, _, _ = setup
    lasot = evaluate(dataset, {"oracle": oracle}, convention="lasot")
    assert lasot["oracle"].overall.success_auc == pytest.approx(100 * 20 / 21)  # absent frames dropped
    excluded = evaluate(dataset, {"oracle": oracle}, exclude_invalid_frames=True)
    assert excluded["oracle"].overall.precision == 100


def test_missing_results(setup):
    dataset, oracle, half, _ = setup
    (half / "Bulb_1.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"Bulb_1\.txt; run the tracker on them, or pass skip_missing=True "
                       r"\(--skip-missing\)"):
        evaluate(dataset, {"oracle": oracle, "half": half})
    evaluation = evaluate(dataset, {"oracle": oracle, "half": half}, skip_missing=True)
    assert evaluation.missing == {"half": ["Bulb_1"]} and "Bulb_1" not in evaluation.sequences
    assert evaluation["oracle"].overall.num_sequences == 3


def test_write_report_files(setup):
    dataset, oracle, half, tmp_path = setup
    evaluation = evaluate(dataset, {"oracle": oracle, "half": half})
    paths = write_report(evaluation, tmp_path / "report")
    expected = {"summary.md", "summary.csv", "attributes.md", "attributes.csv", "sequences.md", "sequences.csv",
                "success.png", "precision.png", "norm_precision.png", "attributes.png"}  # fmt: skip
    assert set(paths) == expected
    for name in expected:
        assert paths[name].is_file() and paths[name].stat().st_size > 0
    image = cv2.imread(str(paths["success.png"]))
    assert image is not None and image.shape[0] > 200
    assert "illumination variation" in paths["attributes.md"].read_text()


def test_cli(setup, capsys):
    _, oracle, half, tmp_path = setup
    from fusion_adapter.cli import COMMANDS

    assert "\n" not in COMMANDS["eval"][1]
    parser = argparse.ArgumentParser()
    eval_cli.add_arguments(parser)
    args = parser.parse_args(
        ["--dataset-root", str(tmp_path / "totb"), "--results", f"oracle={oracle}", str(half),
         "--out", str(tmp_path / "out"), "--split", "totem-train"]
    )  # fmt: skip
    assert eval_cli.run(args) == 0
    output = capsys.readouterr().out
    assert "totb[totem-train]: 2 sequences" in output and "half" in output and "oracle" in output
    assert f"{PERFECT:.1f}" in output and (tmp_path / "out" / "attributes.png").is_file()
    assert "| Tracker | SUC | PRE | NPRE | Sequences |" in (tmp_path / "out" / "summary.md").read_text()
    clash = parser.parse_args(["--dataset-root", str(tmp_path / "totb"), "--results", f"a={oracle}", f"a={half}"])
    with pytest.raises(SystemExit) as stopped:
        eval_cli.run(clash)
    assert stopped.value.code == 2 and "result set names must differ" in capsys.readouterr().err


def test_eval_package_imports_without_matplotlib():
    code = "import sys, fusion_adapter.eval as e; e.ope([[0,0,1,1]], [[0,0,1,1]]); print('matplotlib' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert result.stdout.strip() == "False"
