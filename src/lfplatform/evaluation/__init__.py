"""Evaluation outputs: dashboard figures, predictions as MCAP for Foxglove, the paper-style results tables.

- :mod:`lfplatform.evaluation.figures`: range-image, BEV and calibration figures as (H, W, 3) uint8 RGB arrays,
  and the logger plumbing (:func:`log_validation_figures`, :func:`log_calibration_figure`);
  :mod:`lfplatform.evaluation.frame_3d`: the 3D view of a frame (W&B ``Object3D``, TensorBoard mesh);
  :mod:`lfplatform.evaluation.dashboard_figures`: :class:`DashboardFigures`, the Lightning callback that sends them.
- :mod:`lfplatform.evaluation.prediction_log`: :func:`write_prediction_log` / :func:`read_prediction_log`.
- :mod:`lfplatform.evaluation.tables`: :func:`write_results`, :func:`log_results_table`.

The public names of the submodules are importable from here; a submodule (and matplotlib, for the figures) is
imported on first use of one of its names. The class colours shared by the figures and the Foxglove markers
(:mod:`lfplatform.data.class_colors`) are importable from here too.
"""

from __future__ import annotations

import importlib
from typing import Any

from lfplatform.data.class_colors import CLASS_RGB, FALLBACK_RGB, class_colors

_EXPORTS = {
    "lfplatform.evaluation.figures": (
        "FigureInputError", "bev_figure", "calibration_figure", "log_calibration_figure", "log_validation_figures",
        "range_image_figure", "send_image",
    ),
    "lfplatform.evaluation.dashboard_figures": ("DashboardFigures",),
    "lfplatform.evaluation.prediction_log": (
        "PredictionLogError", "PredictionTopics", "read_prediction_log", "write_prediction_log",
    ),
    "lfplatform.evaluation.tables": (
        "ResultsInputError", "log_results_table", "read_results", "results_markdown", "write_results",
    ),
}
_OWNER = {name: module for module, names in _EXPORTS.items() for name in names}


def __getattr__(name: str) -> Any:
    if name not in _OWNER:
        raise AttributeError(f"module 'lfplatform.evaluation' has no attribute '{name}'")
    return getattr(importlib.import_module(_OWNER[name]), name)


__all__ = ["CLASS_RGB", "FALLBACK_RGB", "class_colors", *sorted(_OWNER)]
