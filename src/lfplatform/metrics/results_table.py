"""Every results table of lfplatform: rows of metrics -> the paper's AP (%) / L2 (cm) table, rendered as markdown
or as dashboard columns, and metric results as NaN-safe JSON.

A run's ``results_<stage>.md`` and printed table (:mod:`lfplatform.evaluation.tables`), the study report's tables
(:mod:`lfplatform.study.report`) and the dashboards' tables are all :class:`ResultsTable`\\ s built here.
AP (a fraction) prints in percent with one decimal, L2 (metres) in centimetres without; a row's metric may be one
value or one value per seed (then the cell is mean ± sample standard deviation). Missing or non-finite entries
print as "-".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import torch

from lfplatform.json_values import strict_json
from lfplatform.metrics.matching import DEFAULT_IOU_THRESHOLDS, MetricInputError

MISSING = "-"
AP_SCALE, AP_DIGITS = 100.0, 1  # fraction -> %
L2_SCALE, L2_DIGITS = 100.0, 0  # m -> cm


@dataclass(frozen=True)
class Cell:
    """One table entry: ``text`` as printed, ``value`` as a dashboard takes it (the printed number; None when missing)."""

    text: str
    value: float | str | None = None


def measurement(mean: float, std: float = math.nan, scale: float = 1.0, digits: int = 4) -> Cell:
    """``mean * scale`` with ``digits`` decimals, followed by `` ± std * scale`` when ``std`` is finite; "-" when
    ``mean`` is not finite."""
    if not math.isfinite(mean):
        return Cell(MISSING)
    text = f"{mean * scale:.{digits}f}"
    return Cell(f"{text} ± {std * scale:.{digits}f}" if math.isfinite(std) else text, float(text))


def mean_and_std(values: Iterable[float | None]) -> tuple[float, float, int]:
    """(mean, sample standard deviation (NaN for fewer than 2), count) of the finite values."""
    finite = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if finite.size == 0:
        return math.nan, math.nan, 0
    std = float(finite.std(ddof=1)) if finite.size > 1 else math.nan
    return float(finite.mean()), std, int(finite.size)


def scalar(value: Any) -> float | None:
    """A scalar result (number, 0-d or one-element tensor / array) as a float; None when absent or not finite."""
    if value is None:
        return None
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        if value.size != 1:
            raise MetricInputError(f"table entries must be scalars, got an array of shape {value.shape}")
        value = value.item()
    number = float(value)
    return number if math.isfinite(number) else None


def _metric_cell(value: Any, scale: float, digits: int) -> Cell:
    """One value -> its cell; a list / tuple of values (one per seed) -> mean ± std."""
    if isinstance(value, (list, tuple)):
        mean, std, _ = mean_and_std(scalar(item) for item in value)
        return measurement(mean, std, scale, digits)
    number = scalar(value)
    return measurement(math.nan if number is None else number, math.nan, scale, digits)


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[str]], *, numbers_right: bool = False) -> str:
    """A markdown table, one line per row, ending with a newline; ``numbers_right`` right-aligns every column
    after the first."""
    rule = ["---", *(["---:" if numbers_right else "---"] * (len(header) - 1))]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(rule) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class ResultsTable:
    """A table as a header and rows of :class:`Cell` (the first column holds the row labels)."""

    header: tuple[str, ...]
    rows: tuple[tuple[Cell, ...], ...]

    def with_column(self, name: str, cells: Sequence[Cell]) -> ResultsTable:
        """This table with one more column on the right."""
        if len(cells) != len(self.rows):
            raise MetricInputError(f"column {name!r} has {len(cells)} cells for {len(self.rows)} rows")
        return ResultsTable((*self.header, name), tuple((*row, cell) for row, cell in zip(self.rows, cells)))

    def markdown(self, *, numbers_right: bool = False) -> str:
        """The table as markdown (see :func:`markdown_table`)."""
        return markdown_table(self.header, ([cell.text for cell in row] for row in self.rows), numbers_right=numbers_right)

    def dashboard(self) -> tuple[list[str], list[list[float | str | None]]]:
        """(columns, data) as ``WandbLogger.log_table`` takes them: numbers as floats, missing as None."""
        return list(self.header), [[cell.value for cell in row] for row in self.rows]


def metric_columns(
    classes: Sequence[str],
    times: Sequence[float],
    iou_thresholds: Mapping[str, float] | None = None,
    *,
    class_label: Callable[[str], str] = str.capitalize,
) -> list[tuple[str, str, float, int]]:
    """The paper's columns as (header, metric name, scale, digits): per class its AP (``AP/<class>``, with the
    class's IoU in the header when known) and L2 at each horizon (``<class>/l2@<t>s``). With several classes every
    header starts with ``class_label(class)``."""
    thresholds = dict(DEFAULT_IOU_THRESHOLDS if iou_thresholds is None else iou_thresholds)
    columns = []
    for name in classes:
        prefix = f"{class_label(name)} " if len(classes) > 1 else ""
        iou = thresholds.get(name)
        columns.append((f"{prefix}AP (%) {iou:g} IoU" if iou is not None else f"{prefix}AP (%)", f"AP/{name}",
                        AP_SCALE, AP_DIGITS))
        columns += [(f"{prefix}L2 (cm) {float(t)} s", f"{name}/l2@{float(t)}s", L2_SCALE, L2_DIGITS) for t in times]
    return columns


def results_table(
    rows: Sequence[tuple[str, Mapping[str, Any]]],
    classes: Sequence[str],
    times: Sequence[float],
    iou_thresholds: Mapping[str, float] | None = None,
    *,
    label: str = "Method",
    class_label: Callable[[str], str] = str.capitalize,
) -> ResultsTable:
    """The paper's table (Tables I-V): one row per (row label, metrics), the columns of :func:`metric_columns`.

    Args:
        rows: (label, {metric name: value}) per row; a value is a number / scalar tensor, or a list of them (one
            per seed) for mean ± sample std. Metrics the table has no column for are ignored.
        classes: class names, one column group each.
        times: forecast horizons (seconds) as computed by ForecastL2AtRecall.
        iou_thresholds: AP IoU per class for the headers; the paper's (vehicle 0.7, others 0.5) by default.
        label: header of the row-label column.
        class_label: how a class name prefixes its headers when there are several classes.
    """
    if not classes:
        raise MetricInputError("a results table needs at least one class name")
    columns = metric_columns(classes, times, iou_thresholds, class_label=class_label)
    cells = tuple(
        (Cell(str(name), str(name)), *(_metric_cell(metrics.get(key), scale, digits) for _, key, scale, digits in columns))
        for name, metrics in rows
    )
    return ResultsTable((label, *(header for header, *_ in columns)), cells)


def paper_table(
    results: Mapping[str, Any],
    classes: Sequence[str] = ("vehicle",),
    times: Sequence[float] = (0.0, 1.0, 3.0),
    iou_thresholds: Mapping[str, float] | None = None,
    method: str = "LaserFlow",
) -> str:
    """Markdown table in the format of the paper's Tables I-III: AP (%) and L2 (cm) per class.

    Args:
        results: merged outputs of :class:`BEVAveragePrecision` ({f"AP/{cls}": AP}) and
            :class:`ForecastL2AtRecall` ({f"{cls}/l2@{t}s": metres}); or a mapping method name -> such a dict to
            get one row per method. Missing or NaN entries print as "-".
        classes: class names, one column group each (the class name prefixes the headers for several).
        times: horizons in seconds, as passed to ForecastL2AtRecall.
        iou_thresholds: IoU per class for the AP header; defaults to the paper's (vehicle 0.7, others 0.5).
        method: row label when ``results`` is a single flat dict.

    Returns:
        The markdown table, one line per row, ending with a newline.
    """
    return results_table(per_method_rows(results, method), classes, times, iou_thresholds).markdown()


def is_per_method(results: Mapping[str, Any]) -> bool:
    """Whether ``results`` maps method names to metric dicts (rather than metric names to values)."""
    return bool(results) and all(isinstance(value, Mapping) for value in results.values())


def per_method_rows(results: Mapping[str, Any], method: str) -> list[tuple[str, Mapping[str, Any]]]:
    """Table rows of ``results``: one per method of a {method: metrics} mapping, else one labelled ``method``."""
    if is_per_method(results):
        return [(str(name), metrics) for name, metrics in results.items()]
    return [(method, results)]


def results_to_json(results: Mapping[str, Any], path: str | Path | None = None, indent: int = 2) -> str:
    """Metric results (nested dicts of tensors / numbers) as JSON; NaN and inf become null.

    Tensors become floats (0-d) or nested lists. When ``path`` is given the JSON is also written there
    (parent folders created).

    Returns:
        The JSON text.
    """
    try:
        text = strict_json(results, indent=indent, sort_keys=True)
    except TypeError as err:
        raise MetricInputError(f"{err}; results must hold tensors or numbers") from None
    if path is not None:
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text + "\n")
    return text
