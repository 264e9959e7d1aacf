"""Tables (text, markdown, CSV) and plots (success, precision, normalized precision, attributes).

``write_metric_report`` does the same for a :class:`MetricEvaluation` (long-term or RGB-T scores): a
summary and a per-sequence table, a precision-recall plot (long-term) or precision / success plots (RGB-T).

matplotlib is imported inside the plotting functions (Agg backend), so importing this module is cheap.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..data.sequence import ATTRIBUTE_NAMES, ATTRIBUTES
from .longterm import LongTermResult
from .metrics import (
    NORM_PRECISION_INDEX,
    NORM_PRECISION_THRESHOLDS,
    PRECISION_INDEX,
    PRECISION_THRESHOLDS,
    SUCCESS_THRESHOLDS,
)
from .results import Evaluation, MetricEvaluation
from .rgbt import RGBTResult


@dataclass(frozen=True)
class Table:
    """A small table of strings and numbers that renders as aligned text, markdown or CSV."""

    columns: tuple[str, ...]
    rows: tuple[tuple[str | float | int, ...], ...]
    title: str = ""
    digits: int = 1  # decimals of floats in text and markdown (CSV keeps full precision)

    def _cells(self) -> list[list[str]]:
        def fmt(value: str | float | int) -> str:
            if isinstance(value, float):
                return "-" if math.isnan(value) else f"{value:.{self.digits}f}"
            return str(value)

        return [[fmt(v) for v in row] for row in self.rows]

    def to_text(self) -> str:
        cells = [list(self.columns), *self._cells()]
        widths = [max(len(row[i]) for row in cells) for i in range(len(self.columns))]
        lines = [self.title] if self.title else []
        for index, row in enumerate(cells):
            lines.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))))
            if index == 0:
                lines.append("  ".join("-" * w for w in widths))
        return "\n".join(lines)

    def to_markdown(self) -> str:
        lines = [f"**{self.title}**", ""] if self.title else []
        lines.append("| " + " | ".join(self.columns) + " |")
        lines.append("|" + "|".join([":---"] + ["---:"] * (len(self.columns) - 1)) + "|")
        lines.extend("| " + " | ".join(row) + " |" for row in self._cells())
        return "\n".join(lines) + "\n"

    def to_csv(self) -> str:
        """Full-precision CSV (numbers unrounded, missing values empty)."""
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(self.columns)
        for row in self.rows:
            writer.writerow(["" if isinstance(v, float) and math.isnan(v) else v for v in row])
        return buffer.getvalue()


def summary_table(evaluation: Evaluation) -> Table:
    """SUC / PRE / NPRE per result set, side by side (the paper's main table)."""
    rows = tuple(
        (t.name, t.overall.success_auc, t.overall.precision, t.overall.norm_precision, t.overall.num_sequences)
        for t in evaluation.trackers
    )
    title = f"{evaluation.dataset} ({len(evaluation.sequences)} sequences, {evaluation.convention} convention)"
    return Table(("Tracker", "SUC", "PRE", "NPRE", "Sequences"), rows, title)


def attribute_table(evaluation: Evaluation) -> Table:
    """Success AUC per attribute: rows result sets, columns All + the 12 attributes (count in the header)."""
    columns = ("Tracker", f"All ({len(evaluation.sequences)})") + tuple(
        f"{a} ({evaluation.attribute_counts[a]})" for a in ATTRIBUTES
    )
    rows = tuple(
        (t.name, t.overall.success_auc)
        + tuple(float("nan") if t.per_attribute[a] is None else t.per_attribute[a].success_auc for a in ATTRIBUTES)
        for t in evaluation.trackers
    )
    return Table(columns, rows, f"Success AUC per attribute on {evaluation.dataset}")


def sequence_table(evaluation: Evaluation) -> Table:
    """SUC / PRE / NPRE of every result set on every sequence (for finding where a tracker fails)."""
    columns = ("Sequence",) + tuple(f"{t.name} {m}" for t in evaluation.trackers for m in ("SUC", "PRE", "NPRE"))
    rows = tuple(
        (name,)
        + tuple(
            v
            for t in evaluation.trackers
            for v in (
                t.per_sequence[name].success_auc,
                t.per_sequence[name].precision,
                t.per_sequence[name].norm_precision,
            )
        )
        for name in evaluation.sequences
    )
    return Table(columns, rows, f"Per-sequence scores on {evaluation.dataset}")


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _ranked_plot(
    plt: Any,
    path: Path,
    curves: Sequence[tuple[str, Any, Any]],
    *,
    xlabel: str,
    ylabel: str,
    xlim: tuple[float, float],
    ylim: tuple[float, float],
    title: str,
    legend: str,
    loc: str,
    marks: Sequence[tuple[float, float]] = (),
) -> Path:
    """Draw ``curves`` (legend label, x, y; best first) on one figure, a dot per curve at ``marks``, save it."""
    figure, axes = plt.subplots(figsize=(6, 4.5), dpi=120)
    for index, (label, xs, ys) in enumerate(curves):
        line = axes.plot(xs, ys, linewidth=2, label=label)
        if marks:
            axes.plot([marks[index][0]], [marks[index][1]], "o", color=line[0].get_color())
    axes.set(xlabel=xlabel, ylabel=ylabel, xlim=xlim, ylim=ylim)
    axes.set_title(title)
    axes.grid(True, alpha=0.3)
    axes.legend(loc=loc, title=legend, fontsize=8)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)
    return path


def plot_curves(evaluation: Evaluation, out_dir: str | Path) -> dict[str, Path]:
    """Draw success, precision and normalized-precision plots, best first, scores in the legend."""
    plt = _pyplot()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    specs = {  # key: thresholds, score attribute, x label, y label, legend title, plot title
        "success": (SUCCESS_THRESHOLDS, "success_auc", "Overlap threshold", "Success rate (%)", "AUC", "Success plot"),
        "precision": (
            PRECISION_THRESHOLDS, "precision", "Location error threshold (px)", "Precision (%)", "PRE", "Precision plot"
        ),
        "norm_precision": (
            NORM_PRECISION_THRESHOLDS, "norm_precision", "Normalized location error threshold",
            "Normalized precision (%)", "NPRE", "Normalized precision plot",
        ),
    }  # fmt: skip
    paths = {}
    for key, (thresholds, score, xlabel, ylabel, label, title) in specs.items():
        ranked = sorted(evaluation.trackers, key=lambda t: getattr(t.overall, score), reverse=True)
        curves = [
            (f"[{getattr(t.overall, score):.1f}] {t.name}", thresholds, getattr(t.overall, f"{key}_curve"))
            for t in ranked
        ]
        paths[key] = _ranked_plot(
            plt, out_dir / f"{key}.png", curves, xlabel=xlabel, ylabel=ylabel,
            xlim=(thresholds[0], thresholds[-1]), ylim=(0, 100), title=f"{title} of OPE on {evaluation.dataset}",
            legend=label, loc="lower left" if key == "success" else "lower right",
        )  # fmt: skip
    return paths


def plot_attributes(evaluation: Evaluation, path: str | Path) -> Path:
    """A grouped bar chart of success AUC per attribute (All first), one bar per result set."""
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    labels = ["All"] + list(ATTRIBUTES)
    count = len(evaluation.trackers)
    width = 0.8 / count
    figure, axes = plt.subplots(figsize=(max(8, 0.9 * len(labels)), 4.5), dpi=120)
    positions = np.arange(len(labels))
    for index, tracker in enumerate(evaluation.trackers):
        values = [tracker.overall.success_auc] + [
            np.nan if tracker.per_attribute[a] is None else tracker.per_attribute[a].success_auc for a in ATTRIBUTES
        ]
        axes.bar(positions + (index - (count - 1) / 2) * width, values, width, label=tracker.name)
    ticks = [f"{a}\n({len(evaluation.sequences) if a == 'All' else evaluation.attribute_counts[a]})" for a in labels]
    axes.set_xticks(positions, ticks, fontsize=8)
    axes.set(ylabel="Success AUC (%)", ylim=(0, 100), xlim=(-0.6, len(labels) - 0.4))
    axes.set_title(f"Success AUC per attribute on {evaluation.dataset} (sequences per attribute in brackets)")
    axes.legend(fontsize=8)
    axes.grid(True, axis="y", alpha=0.3)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)
    return path


def write_report(evaluation: Evaluation, out_dir: str | Path) -> dict[str, Path]:
    """Write summary/attribute/per-sequence tables (markdown + CSV) and the four plots into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    for key, table in (
        ("summary", summary_table(evaluation)),
        ("attributes", attribute_table(evaluation)),
        ("sequences", sequence_table(evaluation)),
    ):
        paths[f"{key}.md"] = out_dir / f"{key}.md"
        paths[f"{key}.md"].write_text(table.to_markdown() + (_legend() if key == "attributes" else ""))
        paths[f"{key}.csv"] = out_dir / f"{key}.csv"
        paths[f"{key}.csv"].write_text(table.to_csv())
    paths.update({f"{k}.png": v for k, v in plot_curves(evaluation, out_dir).items()})
    paths["attributes.png"] = plot_attributes(evaluation, out_dir / "attributes.png")
    return paths


def _legend() -> str:
    return "\n" + ", ".join(f"{a}: {ATTRIBUTE_NAMES[a]}" for a in ATTRIBUTES) + ".\n"


_METRIC_TITLES = {
    "longterm": "VOT long-term precision / recall / F-score",
    "lasher": "LasHeR PR / NPR / SR",
    "rgbt234": "RGBT234 MPR / MSR",
}


def _sequence_scores(result: LongTermResult | RGBTResult, index: int) -> tuple[float, ...]:
    """One sequence's headline numbers: Pr, Re, F at the overall threshold, or PR (NPR) SR."""
    if isinstance(result, LongTermResult):
        best = result.best_index
        precision = float(result.sequence_precision[index, best])
        recall = float(result.sequence_recall[index, best])
        fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
        return precision, recall, float("nan") if math.isnan(recall) else fscore
    values = [float(result.sequence_precision[index, PRECISION_INDEX])]
    if result.sequence_norm_precision is not None:
        values.append(float(result.sequence_norm_precision[index, NORM_PRECISION_INDEX]))
    values.append(float(result.sequence_success[index].mean()))
    return tuple(values)


def _score_names(evaluation: MetricEvaluation) -> tuple[str, ...]:
    return {"longterm": ("Pr", "Re", "F"), "lasher": ("PR", "NPR", "SR"), "rgbt234": ("MPR", "MSR")}[evaluation.metric]


def _headline(result: LongTermResult | RGBTResult) -> tuple[float, ...]:
    if isinstance(result, LongTermResult):
        return result.precision, result.recall, result.fscore
    return tuple(result.as_dict().values())


def metric_summary_table(evaluation: MetricEvaluation) -> Table:
    """The headline scores per result set (fractions, three decimals): Pr / Re / F (and the threshold) or PR ..."""
    names = _score_names(evaluation)
    columns = ("Tracker", *names) + (("Threshold",) if evaluation.metric == "longterm" else ()) + ("Sequences",)
    rows = []
    for name, result in evaluation.results.items():
        extra = (result.threshold,) if isinstance(result, LongTermResult) else ()
        rows.append((name, *_headline(result), *extra, result.num_sequences))
    title = f"{evaluation.dataset} ({len(evaluation.sequences)} sequences, {_METRIC_TITLES[evaluation.metric]})"
    return Table(columns, tuple(rows), title, digits=3)


def metric_sequence_table(evaluation: MetricEvaluation) -> Table:
    """Every sequence's scores per result set (long-term: Pr / Re / F at the result set's chosen threshold)."""
    names = _score_names(evaluation)
    columns = ("Sequence",) + tuple(f"{tracker} {n}" for tracker in evaluation.results for n in names)
    rows = tuple(
        (sequence,) + tuple(v for result in evaluation.results.values() for v in _sequence_scores(result, index))
        for index, sequence in enumerate(evaluation.sequences)
    )
    return Table(columns, rows, f"Per-sequence scores on {evaluation.dataset}", digits=3)


def plot_metric_curves(evaluation: MetricEvaluation, out_dir: str | Path) -> dict[str, Path]:
    """Long-term: the precision-recall plot (the chosen threshold marked); RGB-T: precision, success (and NPR)."""
    plt = _pyplot()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    if evaluation.metric == "longterm":
        ranked = sorted(evaluation.results.items(), key=lambda item: item[1].fscore, reverse=True)  # type: ignore[union-attr]
        curves, marks = [], []
        for name, result in ranked:
            assert isinstance(result, LongTermResult)
            curves.append((f"[{result.fscore:.3f}] {name}", result.recall_curve, result.precision_curve))
            marks.append((result.recall, result.precision))
        paths["precision_recall"] = _ranked_plot(
            plt, out_dir / "precision_recall.png", curves, xlabel="Recall", ylabel="Precision", xlim=(0, 1),
            ylim=(0, 1), title=f"Tracking precision-recall on {evaluation.dataset}", legend="F-score",
            loc="lower left", marks=marks,
        )  # fmt: skip
        return paths
    rgbt234 = evaluation.metric == "rgbt234"
    specs = {  # key: thresholds, curve, score, x label, y label, legend title
        "precision": (PRECISION_THRESHOLDS, "precision_curve", "precision", "Location error threshold (px)",
                      "Precision", "MPR" if rgbt234 else "PR"),
        "success": (SUCCESS_THRESHOLDS, "success_curve", "success", "Overlap threshold", "Success rate",
                    "MSR" if rgbt234 else "SR"),
    }  # fmt: skip
    if not rgbt234:
        specs["norm_precision"] = (NORM_PRECISION_THRESHOLDS, "norm_precision_curve", "norm_precision",
                                   "Normalized location error threshold", "Normalized precision", "NPR")  # fmt: skip
    for key, (thresholds, curve, score, xlabel, ylabel, label) in specs.items():
        ranked = sorted(evaluation.results.items(), key=lambda item: getattr(item[1], score), reverse=True)
        curves = [
            (f"[{getattr(result, score):.3f}] {name}", thresholds, getattr(result, curve)) for name, result in ranked
        ]
        paths[key] = _ranked_plot(
            plt, out_dir / f"{key}.png", curves, xlabel=xlabel, ylabel=ylabel,
            xlim=(thresholds[0], thresholds[-1]), ylim=(0, 1), title=f"{ylabel} plot on {evaluation.dataset} ({label})",
            legend=label, loc="lower left" if key == "success" else "lower right",
        )  # fmt: skip
    return paths


def write_metric_report(evaluation: MetricEvaluation, out_dir: str | Path) -> dict[str, Path]:
    """Write ``summary`` and ``sequences`` tables (markdown + CSV) and the metric's plots into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    for key, table in (("summary", metric_summary_table(evaluation)), ("sequences", metric_sequence_table(evaluation))):
        paths[f"{key}.md"] = out_dir / f"{key}.md"
        paths[f"{key}.md"].write_text(table.to_markdown())
        paths[f"{key}.csv"] = out_dir / f"{key}.csv"
        paths[f"{key}.csv"].write_text(table.to_csv())
    paths.update({f"{k}.png": v for k, v in plot_metric_curves(evaluation, out_dir).items()})
    return paths
