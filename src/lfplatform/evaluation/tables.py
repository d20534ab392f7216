"""A run's results: ``results_<stage>.md`` / ``.json`` files, the printed table and the same table on the dashboards.

The tables are built by :mod:`lfplatform.metrics.results_table`; this module adds the run's stage, the metrics the
paper table does not show, the files and the loggers. Metric names are accepted as validation and test compute
them ("AP/vehicle", "vehicle/l2@1.0s", "vehicle/recall", "calibration/miscalibration") or as logged (the same with
a "val/" or "test/" stage prefix). AP prints in percent, L2 in centimetres.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from lfplatform.atomic_files import write_text_atomic
from lfplatform.metrics.matching import MetricInputError
from lfplatform.metrics.results_table import (
    ResultsTable,
    is_per_method,
    markdown_table,
    measurement,
    metric_columns,
    per_method_rows,
    results_table,
    results_to_json,
)

DEFAULT_TIMES: tuple[float, ...] = (0.0, 1.0, 3.0)
BACKGROUND = "background"


class ResultsInputError(ValueError):
    """Metrics, classes or a results file that cannot make a results table."""


def _table_classes(classes: Sequence[str]) -> tuple[str, ...]:
    names = tuple(name for name in classes if name != BACKGROUND)
    if not names:
        raise ResultsInputError(f"classes {tuple(classes)} holds no object class; pass e.g. ('vehicle',) or the head's classes")
    return names


def _check_stage(stage: str) -> str:
    if not stage or any(character in stage for character in "/\\ ") or stage.startswith("."):
        raise ResultsInputError(f"stage must be a plain name such as 'val' or 'test', got {stage!r}")
    return stage


def _paper_keys(metrics: Mapping[str, Any], stage: str | None) -> dict[str, Any]:
    """Metric names as the results table reads them: stage prefix dropped."""
    renamed: dict[str, Any] = {}
    for key, value in metrics.items():
        name = str(key)
        if stage and name.startswith(f"{stage}/"):
            name = name[len(stage) + 1 :]
        renamed[name] = value
    return renamed


def _paper_table(
    metrics: Mapping[str, Any], classes: Sequence[str], times: Sequence[float], stage: str | None,
    iou_thresholds: Mapping[str, float] | None, method: str,
) -> ResultsTable:
    rows = [(label, _paper_keys(row, stage)) for label, row in per_method_rows(metrics, method)]
    try:
        return results_table(rows, _table_classes(classes), tuple(times), iou_thresholds)
    except MetricInputError as err:
        raise ResultsInputError(str(err)) from None


def _other_metrics(metrics: Mapping[str, Any], classes: Sequence[str], times: Sequence[float], stage: str | None) -> list[tuple[str, float]]:
    """The flat metrics the paper table does not show (recall reached, score threshold, calibration, ...)."""
    if is_per_method(metrics):
        return []
    shown = {key for _, key, *_ in metric_columns(classes, times)}
    extra = []
    for key, value in sorted(_paper_keys(metrics, stage).items()):
        if key in shown:
            continue
        try:
            extra.append((key, float(value)))
        except (TypeError, ValueError):
            raise ResultsInputError(f"metric {key!r} is not a number ({type(value).__name__}); pass scalar results") from None
    return extra


def results_markdown(
    metrics: Mapping[str, Any],
    classes: Sequence[str],
    times: Sequence[float] = DEFAULT_TIMES,
    *,
    stage: str | None = None,
    iou_thresholds: Mapping[str, float] | None = None,
    method: str = "LaserFlow",
) -> str:
    """The results as markdown: a heading, the paper table (AP %, L2 cm per class and horizon), then the other
    metrics as a name / value table.

    Args:
        metrics: flat {name: number} (see the module doc for names), or {method: such a dict} for one table row
            per method.
        classes: class names to report (a leading "background" is dropped, so the head's classes work).
        times: forecast horizons (seconds) as computed by ForecastL2AtRecall.
        stage: "val", "test", ...: names the heading and is stripped as a key prefix.
        iou_thresholds: AP IoU per class for the header (the paper's defaults otherwise); pass the run's
            ``evaluation.ap_iou``.
        method: row label of a flat metrics dict.
    """
    names = _table_classes(classes)
    table = _paper_table(metrics, names, times, stage, iou_thresholds, method)
    lines = [f"# Results{f' ({stage})' if stage else ''}", "", table.markdown().rstrip("\n")]
    extra = _other_metrics(metrics, names, times, stage)
    if extra:
        lines += ["", markdown_table(("Metric", "Value"), ((key, measurement(value).text) for key, value in extra)).rstrip("\n")]
    return "\n".join(lines) + "\n"


def write_results(
    run_dir: str | os.PathLike,
    stage: str,
    metrics: Mapping[str, Any],
    classes: Sequence[str],
    times: Sequence[float] = DEFAULT_TIMES,
    *,
    iou_thresholds: Mapping[str, float] | None = None,
    method: str = "LaserFlow",
) -> tuple[Path, Path]:
    """Write ``results_<stage>.md`` (:func:`results_markdown`) and ``results_<stage>.json`` into ``run_dir``,
    each atomically (temporary file + os.replace).

    The JSON holds {"stage", "method", "classes", "times", "metrics"} with the metrics exactly as given
    (tensors as numbers, NaN/inf as null); :func:`read_results` reads it back.

    Returns:
        (markdown path, JSON path).
    """
    _check_stage(stage)
    names = _table_classes(classes)
    markdown = results_markdown(
        metrics, names, times, stage=stage, iou_thresholds=iou_thresholds, method=method
    )
    payload = {"stage": stage, "method": method, "classes": list(names), "times": [float(t) for t in times],
               "metrics": dict(metrics)}
    try:
        text = results_to_json(payload)
    except MetricInputError as err:
        raise ResultsInputError(str(err)) from None
    directory = Path(run_dir)
    directory.mkdir(parents=True, exist_ok=True)
    markdown_path, json_path = directory / f"results_{stage}.md", directory / f"results_{stage}.json"
    write_text_atomic(markdown_path, markdown)
    write_text_atomic(json_path, text + "\n")
    return markdown_path, json_path


def _restore_nan(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _restore_nan(item) for key, item in value.items()}
    return math.nan if value is None else value


def read_results(json_path: str | os.PathLike) -> dict[str, Any]:
    """A ``results_<stage>.json`` as written by :func:`write_results`, with null metrics back as NaN."""
    path = Path(json_path)
    try:
        payload = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise ResultsInputError(f"cannot read results from {path} ({err}); write it with write_results") from None
    if not isinstance(payload, dict) or not isinstance(payload.get("metrics"), dict):
        raise ResultsInputError(f"{path} has no 'metrics' object; it was not written by write_results")
    payload["metrics"] = _restore_nan(payload["metrics"])
    return payload


def log_results_table(
    loggers: Sequence[Any],
    stage: str,
    metrics: Mapping[str, Any],
    classes: Sequence[str],
    times: Sequence[float] = DEFAULT_TIMES,
    *,
    step: int = 0,
    iou_thresholds: Mapping[str, float] | None = None,
    method: str = "LaserFlow",
) -> int:
    """Put the results table on every dashboard that takes tables, as f"{stage}/results".

    W&B-style loggers (a ``log_table`` method, e.g. WandbLogger) get a wandb.Table of the paper table (numbers
    as floats, missing as None); TensorBoard-style loggers (``experiment.add_text``) get the markdown of
    :func:`results_markdown`; others (CSV) are skipped. Returns how many loggers took it.
    """
    _check_stage(stage)
    names = _table_classes(classes)
    markdown = results_markdown(metrics, names, times, stage=stage, iou_thresholds=iou_thresholds, method=method)
    header, rows = _paper_table(metrics, names, times, stage, iou_thresholds, method).dashboard()
    sent = 0
    for logger in loggers:
        if callable(getattr(logger, "log_table", None)):
            logger.log_table(key=f"{stage}/results", columns=header, data=rows, step=step)
            sent += 1
        elif callable(getattr(getattr(logger, "experiment", None), "add_text", None)):
            logger.experiment.add_text(f"{stage}/results", markdown, step)
            sent += 1
    return sent
