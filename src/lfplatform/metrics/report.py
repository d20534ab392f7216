"""Reporting: the paper's results tables as markdown, and JSON export of metric results."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from lfplatform.json_values import strict_json
from lfplatform.metrics.matching import DEFAULT_IOU_THRESHOLDS, MetricInputError

MISSING = "-"


def _number(value: Any) -> float | None:
    """A scalar result as a float, None when absent or not finite."""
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


def _row_cells(results: Mapping[str, Any], classes: Sequence[str], times: Sequence[float]) -> list[str]:
    cells = []
    for name in classes:
        ap = _number(results.get(f"AP/{name}"))
        cells.append(MISSING if ap is None else f"{100.0 * ap:.1f}")
        for time in times:
            l2 = _number(results.get(f"{name}/l2@{float(time)}s"))
            cells.append(MISSING if l2 is None else f"{100.0 * l2:.0f}")
    return cells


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
    if not classes:
        raise MetricInputError("paper_table needs at least one class name")
    thresholds = dict(DEFAULT_IOU_THRESHOLDS if iou_thresholds is None else iou_thresholds)
    rows = (
        dict(results)
        if results and all(isinstance(value, Mapping) for value in results.values())
        else {method: results}
    )
    header = ["Method"]
    for name in classes:
        prefix = f"{name.capitalize()} " if len(classes) > 1 else ""
        iou = thresholds.get(name)
        header.append(f"{prefix}AP (%) {iou:g} IoU" if iou is not None else f"{prefix}AP (%)")
        header.extend(f"{prefix}L2 (cm) {float(time)} s" for time in times)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    for label, row in rows.items():
        lines.append("| " + " | ".join([str(label), *_row_cells(row, classes, times)]) + " |")
    return "\n".join(lines) + "\n"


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
