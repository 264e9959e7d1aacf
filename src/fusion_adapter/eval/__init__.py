"""Evaluation: run a tracker over a dataset, OPE metrics, attribute tables, plots and reports.

    result = fa.eval.ope(pred_boxes, gt_boxes, valid=visible)       # one sequence, percent
    summary = fa.eval.run_tracker(tracker, dataset, "results/mytracker", workers=2)
    evaluation = fa.eval.evaluate(dataset, {"mine": "results/mytracker"})
    fa.eval.write_report(evaluation, "report/")
    lt = fa.eval.longterm([boxes], [scores], [gt_with_nan_rows], image_sizes=[(w, h)])   # VOT Pr / Re / F
    rgbt = fa.eval.rgbt([boxes], [gt], convention="lasher")                            # PR / NPR / SR

These are the names a user calls; the building blocks (IoU conventions, per-frame errors, the runner's record
and path helpers) stay in their modules: ``fa.eval.metrics``, ``runner``, ``results``, ``longterm``, ``rgbt``.
Light to import: numpy and tqdm only; matplotlib loads when a plot is drawn.
"""

from .longterm import LongTermResult, longterm
from .metrics import (
    CONVENTIONS,
    NORM_PRECISION_THRESHOLDS,
    PRECISION_THRESHOLDS,
    SUCCESS_THRESHOLDS,
    OPEResult,
    aggregate_ope,
    ope,
)
from .protocol import Tracker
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
)
from .rgbt import RGBTResult, rgbt
from .runner import (
    RunSummary,
    confidence_path,
    read_record,
    read_results,
    results_path,
    run_tracker,
    track_sequence,
    write_results,
)

__all__ = [
    "CONVENTIONS",
    "NORM_PRECISION_THRESHOLDS",
    "PRECISION_THRESHOLDS",
    "SUCCESS_THRESHOLDS",
    "Evaluation",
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
    "confidence_path",
    "evaluate",
    "evaluate_longterm",
    "evaluate_rgbt",
    "longterm",
    "metric_sequence_table",
    "metric_summary_table",
    "ope",
    "plot_attributes",
    "plot_curves",
    "plot_metric_curves",
    "read_confidences",
    "read_record",
    "read_results",
    "results_path",
    "rgbt",
    "run_tracker",
    "sequence_table",
    "summary_table",
    "track_sequence",
    "write_metric_report",
    "write_report",
    "write_results",
]
