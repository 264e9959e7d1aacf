"""Evaluation: run a tracker over a dataset, OPE metrics, attribute tables, plots and reports.

    result = fa.eval.ope(pred_boxes, gt_boxes, valid=visible)       # one sequence, percent
    summary = fa.eval.run_tracker(tracker, dataset, "results/mytracker", workers=2)
    evaluation = fa.eval.evaluate(dataset, {"mine": "results/mytracker"})
    fa.eval.write_report(evaluation, "report/")

Light to import: numpy and tqdm only; matplotlib loads when a plot is drawn.
"""

from .metrics import (
    CONVENTIONS,
    NORM_PRECISION_THRESHOLDS,
    PRECISION_THRESHOLDS,
    SUCCESS_THRESHOLDS,
    FrameErrors,
    OPEResult,
    aggregate_ope,
    center_errors,
    iou_continuous,
    iou_pixel_inclusive,
    ope,
)
from .protocol import Box, Tracker
from .report import Table, attribute_table, plot_attributes, plot_curves, sequence_table, summary_table, write_report
from .results import Evaluation, ResultsMismatchError, TrackerEvaluation, evaluate, record_mismatch
from .runner import (
    RunSummary,
    check_first_box,
    distributed_shard,
    is_finished,
    read_record,
    read_results,
    record_path,
    results_path,
    run_provenance,
    run_tracker,
    sequence_record,
    times_path,
    track_sequence,
    write_results,
)

__all__ = [
    "CONVENTIONS",
    "NORM_PRECISION_THRESHOLDS",
    "PRECISION_THRESHOLDS",
    "SUCCESS_THRESHOLDS",
    "Box",
    "Evaluation",
    "FrameErrors",
    "OPEResult",
    "ResultsMismatchError",
    "RunSummary",
    "Table",
    "Tracker",
    "TrackerEvaluation",
    "aggregate_ope",
    "attribute_table",
    "center_errors",
    "check_first_box",
    "distributed_shard",
    "evaluate",
    "iou_continuous",
    "iou_pixel_inclusive",
    "is_finished",
    "ope",
    "plot_attributes",
    "plot_curves",
    "read_record",
    "read_results",
    "record_mismatch",
    "record_path",
    "results_path",
    "run_provenance",
    "run_tracker",
    "sequence_record",
    "sequence_table",
    "summary_table",
    "times_path",
    "track_sequence",
    "write_report",
    "write_results",
]
