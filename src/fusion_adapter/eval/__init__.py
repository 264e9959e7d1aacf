"""Evaluation: run a tracker over a dataset, OPE metrics, attribute tables, plots and reports.

    result = fa.eval.ope(pred_boxes, gt_boxes, valid=visible)       # one sequence, percent
    summary = fa.eval.run_tracker(tracker, dataset, "results/mytracker", workers=2)
    evaluation = fa.eval.evaluate(dataset, {"mine": "results/mytracker"})
    fa.eval.write_report(evaluation, "report/")
    lt = fa.eval.longterm([boxes], [scores], [gt_with_nan_rows], image_sizes=[(w, h)])   # VOT Pr / Re / F
    rgbt = fa.eval.rgbt([boxes], [gt], convention="lasher")                            # PR / NPR / SR

Light to import: numpy and tqdm only; matplotlib loads when a plot is drawn.
"""

from .longterm import FIRST_FRAME_RULES, LongTermResult, longterm, longterm_thresholds, vot_overlaps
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
from .report import (
    Table,
    attribute_table,
    metric_sequence_table,
    metric_summary_table,
    plot_attributes,
    plot_curves,
    plot_metric_curves,
    sequence_table,
    summary_table,
    write_metric_report,
    write_report,
)
from .results import (
    Evaluation,
    MetricEvaluation,
    ResultsMismatchError,
    TrackerEvaluation,
    evaluate,
    evaluate_longterm,
    evaluate_rgbt,
    read_confidences,
    record_mismatch,
)
from .rgbt import RGBT_CONVENTIONS, RGBTResult, rgbt
from .runner import (
    RunSummary,
    check_first_box,
    confidence_path,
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
    "FIRST_FRAME_RULES",
    "NORM_PRECISION_THRESHOLDS",
    "PRECISION_THRESHOLDS",
    "RGBT_CONVENTIONS",
    "SUCCESS_THRESHOLDS",
    "Box",
    "Evaluation",
    "FrameErrors",
    "LongTermResult",
    "MetricEvaluation",
    "OPEResult",
    "RGBTResult",
    "ResultsMismatchError",
    "RunSummary",
    "Table",
    "Tracker",
    "TrackerEvaluation",
    "aggregate_ope",
    "attribute_table",
    "center_errors",
    "check_first_box",
    "confidence_path",
    "distributed_shard",
    "evaluate",
    "evaluate_longterm",
    "evaluate_rgbt",
    "iou_continuous",
    "iou_pixel_inclusive",
    "is_finished",
    "longterm",
    "longterm_thresholds",
    "metric_sequence_table",
    "metric_summary_table",
    "ope",
    "plot_attributes",
    "plot_curves",
    "plot_metric_curves",
    "read_confidences",
    "read_record",
    "read_results",
    "record_mismatch",
    "record_path",
    "results_path",
    "rgbt",
    "run_provenance",
    "run_tracker",
    "sequence_record",
    "sequence_table",
    "summary_table",
    "times_path",
    "track_sequence",
    "vot_overlaps",
    "write_metric_report",
    "write_report",
    "write_results",
]
